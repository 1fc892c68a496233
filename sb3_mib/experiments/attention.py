"""Attention maps of the transformer fusion: where one sensor's token looks in an image (``plots attention``).

For a few frames of an episode of a trained model (deterministic actions), :func:`attention_frames` reads the
critic's encoder (the one the representation losses train) and returns, with the newest image frame, the attention
that the query sensor's newest token pays to each of the image's G x G cells, averaged over heads and layers, and
the share of that token's attention that falls on the image at all. :func:`draw_attention` draws them.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np


@dataclasses.dataclass
class AttentionFrame:
    """One frame: what the camera saw and where the query token looked."""

    step: int
    """Agent steps since the episode's start."""
    image: np.ndarray
    """The newest frame of the image key, ``(H, W, 3)`` uint8 (or ``(H, W)`` for a one-channel image)."""
    cells: np.ndarray
    """Attention on each cell, ``(G, G)``, rows top to bottom, as fractions of the query token's attention."""
    share: float
    """The query token's attention on the image's cells in all (the rest goes to the other sensors' tokens)."""


def transformer_encoder(model: Any) -> Any:
    """The model's critic encoder if it has the transformer fusion, else a ``ValueError`` naming the fix."""
    encoder = getattr(getattr(model, "policy", None), "encoder", None)
    if getattr(encoder, "mixer", None) is None:
        raise ValueError(
            "this model has no transformer fusion, so no attention to draw; train one with "
            "policy_kwargs={'features_extractor_kwargs': {'fusion': 'transformer'}} (or mib_transformer, locotransformer_sac)"
        )
    return encoder


def attention_frames(
    model: Any, env: Any, steps: Sequence[int], image_key: str = "image", query: str = "proprio", seed: int = 0
) -> list[AttentionFrame]:
    """Run one episode of ``model`` on ``env`` and read the attention at the agent steps ``steps``.

    :param model: a loaded SB3 model whose policy's encoder has the transformer fusion
    :param env: a Gymnasium env with the model's observation space (not vectorised)
    :param steps: agent steps to read, from 0 (the reset's observation); an episode that ends earlier gives fewer
    :param image_key: the image whose cells to show
    :param query: the sensor whose token attends (its newest step, for a history)
    :param seed: the episode's reset seed
    """
    import torch as th
    from stable_baselines3.common.preprocessing import preprocess_obs

    encoder = transformer_encoder(model)
    mixer = encoder.mixer
    if env.observation_space != model.observation_space:
        raise ValueError(
            f"the env's observations {env.observation_space} are not the model's {model.observation_space}: "
            "pass the env options it trained with (--env-kwargs: image_size, sensors, vector_history, ...)"
        )
    for name, kind in ((image_key, "image"), (query, "query")):
        if name not in mixer.token_slices:
            raise ValueError(f"{kind} sensor {name!r} is not among the fusion's sensors {mixer.sensors}")
    images = tuple(mixer.cell_projections)
    if image_key not in images:
        raise ValueError(f"{image_key!r} is not an image sensor of the fusion; its images are {images}")
    if query in images:
        raise ValueError(f"the query must be a vector sensor (proprio, touch), not the image {query!r}")
    row, cells = mixer.token_slices[query].stop - 1, mixer.token_slices[image_key]
    wanted, frames = set(steps), []
    observation, _ = env.reset(seed=seed)
    for step in range(max(wanted) + 1):
        if step in wanted:
            tensors, _ = model.policy.obs_to_tensor(observation)
            inputs = preprocess_obs(tensors, model.observation_space, normalize_images=model.policy.normalize_images)
            with th.no_grad():
                codes = {key: module(inputs[key]) for key, module in encoder.encoders.items()}
                weights = mixer.attention(codes).mean(dim=0)[0, row]  # mean over layers; the query token's row
            on_cells = weights[cells].cpu().numpy()
            image = np.asarray(observation[image_key])
            colour = image_key != "depth" and image.shape[0] % 3 == 0  # depth's frames are one channel each
            newest = image[-3:].transpose(1, 2, 0) if colour else image[-1]
            share = float(on_cells.sum())
            frames.append(AttentionFrame(step, newest, (on_cells / share).reshape(mixer.grid, mixer.grid), share))
        action, _ = model.predict(observation, deterministic=True)
        observation, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            break
    return frames


def draw_attention(frames: Sequence[AttentionFrame], title: str, output: Path, query: str = "proprio") -> Path:
    """Two rows, a column per frame: the image as the camera saw it, and the attention on its cells laid over it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not frames:
        raise ValueError("no frames to draw: the episode ended before the first step asked for")
    fig, axes = plt.subplots(2, len(frames), figsize=(2.6 * len(frames) + 1.2, 5.6), squeeze=False)
    top = max(float(frame.cells.max()) for frame in frames)  # one colour scale for every panel
    for column, frame in enumerate(frames):
        height, width = frame.image.shape[:2]
        gray = "gray" if frame.image.ndim == 2 else None
        axes[0, column].imshow(frame.image, cmap=gray, interpolation="nearest")
        axes[0, column].set_title(f"step {frame.step}", fontsize=9)
        axes[1, column].imshow(frame.image, cmap=gray, interpolation="nearest")
        shown = axes[1, column].imshow(
            frame.cells, cmap="viridis", alpha=0.6, extent=(0, width, height, 0), interpolation="nearest", vmin=0, vmax=top
        )
        axes[1, column].set_title(f"{100 * frame.share:.0f}% on the image", fontsize=9)
        for ax in axes[:, column]:
            ax.axis("off")
    fig.colorbar(shown, ax=axes[1].tolist(), shrink=0.9, label="share per cell")
    fig.suptitle(title, fontsize=9)
    output.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(output, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return output
