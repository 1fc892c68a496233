"""Write a grid of egocentric frames (``docs/egocentric.png``, shown in the README), or of colour beside depth (``--depth``,
``docs/depth.png``, shown in ``docs/tasks.md``).

Top row: the newest egocentric frame of each task, clean. Bottom row: the hurdle walker and cheetah,
clean and with the natural-video background perturbation (the offline ``"noise"`` source, or the
folder given with ``--background``). With ``--depth``, one row per task (the hurdle walker, the hurdle cheetah, the
Ant): colour and depth (``sensors=(..., "depth")``, darker is nearer, white 12.75 m or farther), clean and with the
natural-video background, which changes the colour image only. Usage::

    MUJOCO_GL=egl python -m sb3_mib.envs.preview docs/egocentric.png [--quality paper] [--background FOLDER]
    MUJOCO_GL=egl python -m sb3_mib.envs.preview docs/depth.png --depth
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np

from sb3_mib.envs.egocentric import make_env

PANEL_TASKS = ("hurdle_walker_walk", "hurdle_walker_run", "hurdle_cheetah_run", "ant_empty")
LABELS = {
    "hurdle_walker_walk": "HurdleWalkerWalk",
    "hurdle_walker_run": "HurdleWalkerRun",
    "hurdle_cheetah_run": "HurdleCheetahRun",
    "ant_empty": "AntEmpty",
}


def egocentric_observation(
    task: str, seed: int, quality: str, background: Any = None, image_size: int = 84, sensors: tuple[str, ...] = ("image",)
) -> dict[str, np.ndarray]:
    """Return the observation of ``task`` one step after an upright start.

    :param task: a key of ``sb3_mib.envs.egocentric.TASKS``.
    :param seed: reset seed (fixes the hurdle layout and the background video).
    :param quality: ``"paper"`` or ``"fast"``.
    :param background: the env's ``background`` option.
    :param image_size: image height and width.
    :param sensors: the env's ``sensors`` option.
    """
    env = make_env(
        task, image_size=image_size, render_quality=quality, background=background, background_split="test", sensors=sensors
    )
    env.reset(seed=seed)
    base: Any = env.unwrapped
    physics = base.physics
    if base.task_spec.domain != "ant":
        # DMC starts the planar robots at a random pitch; show the view of an upright robot.
        physics.named.data.qpos["rooty"] = 0.0
        physics.forward()
    obs, *_ = env.step(np.zeros(env.action_space.shape, dtype=np.float32))
    env.close()
    return obs


def egocentric_frame(task: str, seed: int, quality: str, background: Any = None, image_size: int = 84) -> np.ndarray:
    """Return the newest egocentric frame (H, W, 3) of ``task`` one step after an upright start (see
    :func:`egocentric_observation` for the arguments)."""
    return egocentric_observation(task, seed, quality, background, image_size)["image"][-3:].transpose(1, 2, 0)


def make_depth_grid(quality: str = "paper", background: Any = "noise", seed: int = 1, scale: int = 2) -> np.ndarray:
    """Return colour beside depth for three tasks, clean and with a natural background, as a uint8 (H, W, 3) image.

    :param quality: render quality of every panel.
    :param background: background of the perturbed panels.
    :param seed: reset seed of every panel.
    :param scale: nearest-neighbour upscaling of the 84x84 frames.
    """
    from PIL import Image, ImageDraw

    size, label_h = 84 * scale, 14
    tasks = ("hurdle_walker_walk", "hurdle_cheetah_run", "ant_empty")
    grid = Image.new("RGB", (4 * size, len(tasks) * (size + label_h)), "white")
    draw = ImageDraw.Draw(grid)
    for row, task in enumerate(tasks):
        panels = []
        for name, bg in (("clean", None), ("video bg", background)):
            obs = egocentric_observation(task, seed, quality, bg, sensors=("image", "depth"))
            depth = np.repeat(obs["depth"][-1][:, :, None], 3, axis=2)
            panels += [(f"{LABELS[task]} {name}", obs["image"][-3:].transpose(1, 2, 0)), (f"depth, {name}", depth)]
        for col, (label, frame) in enumerate(panels):
            x, y = col * size, row * (size + label_h)
            draw.text((x + 3, y + 1), label, fill="black")
            grid.paste(Image.fromarray(frame).resize((size, size), Image.Resampling.NEAREST), (x, y + label_h))
    return np.asarray(grid)


def make_grid(quality: str = "paper", background: Any = "noise", seed: int = 1, scale: int = 2) -> np.ndarray:
    """Return the preview grid as a uint8 (H, W, 3) image with labels.

    :param quality: render quality of every panel.
    :param background: background of the perturbed panels.
    :param seed: reset seed of every panel.
    :param scale: nearest-neighbour upscaling of the 84x84 frames.
    """
    from PIL import Image, ImageDraw

    panels = [(LABELS[t], egocentric_frame(t, seed, quality)) for t in PANEL_TASKS]
    for task in ("hurdle_walker_walk", "hurdle_cheetah_run"):
        panels.append((f"{LABELS[task]} clean", egocentric_frame(task, seed, quality)))
        panels.append((f"{LABELS[task]} + video bg", egocentric_frame(task, seed, quality, background)))
    size = 84 * scale
    label_h = 14
    grid = Image.new("RGB", (4 * size, 2 * (size + label_h)), "white")
    draw = ImageDraw.Draw(grid)
    for i, (label, frame) in enumerate(panels):
        row, col = divmod(i, 4)
        x, y = col * size, row * (size + label_h)
        draw.text((x + 3, y + 1), label, fill="black")
        grid.paste(Image.fromarray(frame).resize((size, size), Image.Resampling.NEAREST), (x, y + label_h))
    return np.asarray(grid)


def main(argv: list[str] | None = None) -> None:
    """Command-line entry point.

    :param argv: arguments (None: ``sys.argv``).
    """
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("out", type=Path, help="PNG file to write")
    parser.add_argument("--quality", default="paper", choices=["paper", "fast"])
    parser.add_argument("--background", default="noise", help="'noise' or a folder of videos")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--depth", action="store_true", help="colour beside depth, clean and with a background")
    args = parser.parse_args(argv)
    from PIL import Image

    args.out.parent.mkdir(parents=True, exist_ok=True)
    grid = (make_depth_grid if args.depth else make_grid)(args.quality, args.background, args.seed)
    Image.fromarray(grid).save(args.out, optimize=True)
    print(f"wrote {args.out} ({args.out.stat().st_size / 1024:.0f} KB)")


if __name__ == "__main__":
    main()
