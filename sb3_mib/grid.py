"""Grids of contenders x tasks x seeds: one training run per cell, evaluated every N environment steps.

The engine behind ``benchmarks/learning.py``; usable on its own to put a new method beside MIB::

    from sb3_mib.grid import RunSpec, run_grid
    specs = [RunSpec("mib", "sb3_mib/HurdleWalkerWalk-v0", seed, env_steps=20_000, eval_every=4_000) for seed in (0, 1)]
    results = run_grid(specs, "grid_out")                  # one process; ray_local=2 or ray_address="auto" for Ray

Each run trains one contender of :mod:`sb3_mib.baselines.registry` and evaluates it with SB3's
:class:`~stable_baselines3.common.callbacks.EvalCallback` (deterministic actions, on an env of its own) before
training and then every ``eval_every`` ENVIRONMENT steps. A finished run is written as one JSON file; a grid
that is started again skips the runs already written, and resumes a run in flight from its checkpoint (the
model, the replay buffer and the evaluations, saved after every evaluation), so an interruption loses at most
the steps since the last evaluation.
On Ray each run is one task, and the result travels back to the driver, which writes every file, so a
cluster needs no shared file system (checkpoints, off by default there, do need one).

Every finished run is also evaluated zero-shot (:class:`ZeroShot`, the paper's robustness tests) on its final
model, which is kept beside its result (``seed_<s>.zip``): a grid that asks for zero-shot results a run lacks
evaluates that run's saved model, without retraining it. :func:`robustness_summary`, :func:`robustness_table` and
:func:`plot_robustness` give the paper's Tables 2 and 3 and the return against the noise level.
"""

from __future__ import annotations

import dataclasses
import io
import json
import logging
import math
import os
import shutil
import tempfile
import time
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.callbacks import BaseCallback, EvalCallback

from sb3_mib.evaluate import (
    CLEAN,
    Condition,
    _fmt,
    env_folder_name,
    evaluate_model,
    interquartile_mean,
    load_for_evaluation,
    make_conditions,
    noise_condition_name,
    stratified_bootstrap_ci,
    summarize,
)


@dataclasses.dataclass
class RunSpec:
    """One cell of a grid.

    :param method: a name of :data:`sb3_mib.baselines.registry.CONTENDERS` (``"mib"``, ``"vanilla_sac"``, ...)
    :param task: env id
    :param seed: training seed (the evaluation env is seeded with ``seed + 10_000``)
    :param env_steps: training budget in ENVIRONMENT steps (agent steps x action repeat, the paper's unit)
    :param eval_every: evaluation period in environment steps
    :param eval_episodes: episodes per evaluation (the paper: 10)
    :param env_kwargs: options of ``gymnasium.make`` for the training and the evaluation env
    :param overrides: constructor arguments of the contender (batch size, policy_kwargs, ...)
    :param device: torch device
    """

    method: str
    task: str
    seed: int
    env_steps: int
    eval_every: int
    eval_episodes: int = 10
    env_kwargs: dict[str, Any] = dataclasses.field(default_factory=dict)
    overrides: dict[str, Any] = dataclasses.field(default_factory=dict)
    device: str = "auto"

    @property
    def action_repeat(self) -> int:
        """Environment steps per agent step."""
        from sb3_mib.plots import default_action_repeat

        return int(self.env_kwargs.get("action_repeat") or default_action_repeat(self.task))

    @property
    def relative_path(self) -> Path:
        """Where the run's result lives inside a grid folder."""
        return Path("per_run") / self.method / env_folder_name(self.task) / f"seed_{self.seed}.json"

    def to_dict(self) -> dict[str, Any]:
        """The spec as JSON-ready data (what a result file records)."""
        return dataclasses.asdict(self)

    def identity(self) -> dict[str, Any]:
        """What makes two specs the same run: everything but the device, as JSON reads it back."""
        return {key: value for key, value in json.loads(json.dumps(self.to_dict())).items() if key != "device"}

    def check(self) -> None:
        """Raise a ValueError now for what would otherwise fail only after training.

        :raises ValueError: for an evaluation period that does not fit the budget or the action repeat, or for
            arguments a result file cannot record (JSON)
        """
        if self.env_steps <= 0 or self.eval_episodes <= 0:
            raise ValueError(f"env_steps ({self.env_steps}) and eval_episodes ({self.eval_episodes}) must be positive")
        repeat = self.action_repeat
        if self.eval_every < repeat or self.eval_every % repeat or self.env_steps % self.eval_every:
            raise ValueError(
                f"eval_every ({self.eval_every}) must be a multiple of the action repeat ({repeat}) and divide "
                f"env_steps ({self.env_steps}), so that the last evaluation is the end of training"
            )
        try:
            json.dumps(self.to_dict())
        except TypeError as error:
            raise ValueError(
                f"{self.method} on {self.task}: the result file records the spec as JSON, and {error}; pass classes "
                "by name (e.g. activation_fn as a string resolved in the env or policy) or leave them at their defaults"
            ) from error


@dataclasses.dataclass
class ZeroShot:
    """The zero-shot evaluation of a finished run (SPEC section 2; the paper's Tables 2 and 3).

    The final model, deterministic actions, ``episodes`` episodes under each condition: clean, proprio white noise
    at each of ``noise_stds``, natural backgrounds. The eval env is seeded with ``seed`` for every run, so every
    method and seed meets the same episodes (hurdle layouts, noise draws, background videos).

    :param noise_stds: the white-noise sweep, standard deviations in the proprioception's units (the paper gives none)
    :param table_std: the level the tables report; one of ``noise_stds``
    :param background: a folder of videos (its test split is used) or ``"noise"``, the offline procedural source
    :param episodes: episodes per condition (the paper: 10)
    :param seed: the eval env's seed
    """

    noise_stds: tuple[float, ...] = (0.05, 0.1, 0.2, 0.4)
    table_std: float = 0.1
    background: str = "noise"
    episodes: int = 10
    seed: int = 20_000

    def check(self) -> None:
        """Raise now for what would fail only after training.

        :raises ValueError: for a ``table_std`` outside the sweep, a bad std or no episodes
        :raises FileNotFoundError: for a video folder that does not exist
        """
        if self.episodes <= 0:
            raise ValueError(f"zero-shot episodes must be positive, got {self.episodes}")
        if self.table_std not in self.noise_stds:
            raise ValueError(f"the tables' noise level {self.table_std} must be one of the sweep {self.noise_stds}")
        self.conditions()

    def conditions(self) -> list[Condition]:
        """Clean, white noise at each level, natural backgrounds (:func:`sb3_mib.evaluate.make_conditions`)."""
        return make_conditions(self.noise_stds, self.background)

    def key(self) -> dict[str, Any]:
        """What makes two zero-shot evaluations the same, as JSON reads it back (not ``table_std``: the tables'
        choice among the levels measured)."""
        key = dataclasses.asdict(self)
        del key["table_std"]
        return json.loads(json.dumps(key))

    @property
    def table_condition(self) -> str:
        """The name of the white-noise condition the tables report."""
        return noise_condition_name(self.table_std)


def zero_shot_returns(model: Any, spec: RunSpec, zero_shot: ZeroShot) -> dict[str, Any]:
    """Evaluate ``model`` (the run's final model) under every zero-shot condition.

    :return: ``key`` (:meth:`ZeroShot.key`), ``returns`` (condition -> the episodes' returns) and ``seconds``
    """
    start = time.perf_counter()
    returns = {}
    for condition in zero_shot.conditions():
        env_kwargs = {**spec.env_kwargs, **condition.env_kwargs}
        returns[condition.name] = evaluate_model(model, spec.task, env_kwargs, zero_shot.episodes, zero_shot.seed)[0]
    return {"key": zero_shot.key(), "returns": returns, "seconds": time.perf_counter() - start}


def load_final_model(spec: RunSpec, path: Path) -> Any:
    """Load a run's saved final model for evaluation (no env, a 1-transition replay buffer)."""
    from sb3_mib.baselines.registry import CONTENDERS

    return load_for_evaluation(CONTENDERS[spec.method].algorithm, path, spec.device)


class EvalFromStart(EvalCallback):
    """SB3's EvalCallback (deterministic, quiet) that also evaluates the untrained policy: curves start at step 0.

    :param eval_env: the evaluation env
    :param history: ``(timesteps, results)`` of a resumed run's earlier evaluations; the start is not evaluated again
    :param kwargs: EvalCallback's other arguments
    """

    def __init__(self, eval_env: Any, history: tuple[list[int], list[list[float]]] | None = None, **kwargs: Any):
        super().__init__(eval_env, deterministic=True, verbose=0, warn=False, **kwargs)
        self.resumed = history is not None
        if history is not None:
            self.evaluations_timesteps, self.evaluations_results = list(history[0]), [list(r) for r in history[1]]

    def _on_training_start(self) -> None:
        super()._on_training_start()
        if not self.resumed:
            self._on_step()  # n_calls is still 0, so EvalCallback's period test passes


class RunCheckpoint(BaseCallback):
    """After each evaluation (as EvalCallback's ``callback_after_eval``): the model, its replay buffer and the
    evaluations so far, so that :func:`run_one` resumes an interrupted run from there.

    A checkpoint is a folder ``<folder>/current`` holding the model, the buffer and ``state.json`` (the spec's
    identity, the agent steps, the evaluations, the training time). A new one is written whole into ``next/`` and
    then swapped in, so an interruption at any moment leaves a complete checkpoint (``current/``, or mid-swap
    ``next/`` or ``previous/``), which :meth:`latest` finds. The transition of the step being checkpointed is lost (SB3 stores
    it after the callbacks). Random-number states are not saved: a resumed run continues from the checkpoint, not
    bit for bit as the uninterrupted run would have.

    :param folder: the run's checkpoint folder
    :param spec: the run
    :param seconds_before: training time of the earlier segments of the run
    :param started: Unix time the run's first segment started
    """

    MODEL, BUFFER, STATE = "model.zip", "replay_buffer.pkl", "state.json"

    def __init__(self, folder: Path, spec: RunSpec, seconds_before: float = 0.0, started: float | None = None):
        super().__init__()
        self.folder, self.spec, self.seconds_before = folder, spec, seconds_before
        self.segment_start, self.started = time.perf_counter(), time.time() if started is None else started

    def seconds(self) -> float:
        """Training time of the whole run so far, resumed segments included."""
        return self.seconds_before + time.perf_counter() - self.segment_start

    @classmethod
    def _complete(cls, path: Path) -> bool:
        return all((path / name).is_file() for name in (cls.MODEL, cls.BUFFER, cls.STATE))

    @classmethod
    def latest(cls, folder: Path) -> tuple[Path, dict[str, Any]] | None:
        """The newest complete checkpoint in ``folder`` (``current/``, or ``next/`` or ``previous/`` after a crash
        mid-swap) and its state, or None."""
        found = [folder / name for name in ("current", "next", "previous") if cls._complete(folder / name)]
        states = [(json.loads((path / cls.STATE).read_text()), path) for path in found]
        if not states:
            return None
        state, path = max(states, key=lambda item: item[0]["agent_steps"])
        return path, state

    @classmethod
    def settle(cls, folder: Path, path: Path) -> Path:
        """Make the checkpoint at ``path`` (from :meth:`latest`) the folder's ``current/`` one, finishing a swap
        that a crash interrupted; returns its path."""
        if path.name == "next":
            cls._swap_in(folder)
        elif path.name == "previous":
            shutil.rmtree(folder / "current", ignore_errors=True)
            os.replace(path, folder / "current")
        return folder / "current"

    @classmethod
    def _swap_in(cls, folder: Path) -> None:
        # At every moment one complete checkpoint exists: next/ is whole before current/ moves aside.
        staged, current, previous = folder / "next", folder / "current", folder / "previous"
        if cls._complete(current):
            shutil.rmtree(previous, ignore_errors=True)
            os.replace(current, previous)
        os.replace(staged, current)
        shutil.rmtree(previous, ignore_errors=True)

    def _on_step(self) -> bool:
        evaluations = self.parent
        if self.num_timesteps == 0 or evaluations is None:
            return True  # nothing to resume from before the first gradient step
        staged = self.folder / "next"
        shutil.rmtree(staged, ignore_errors=True)
        staged.mkdir(parents=True)
        self.model.save(staged / self.MODEL)
        self.model.save_replay_buffer(staged / self.BUFFER)  # type: ignore[attr-defined]
        state = {
            "spec": self.spec.identity(),
            "agent_steps": int(self.num_timesteps),
            "timesteps": [int(t) for t in evaluations.evaluations_timesteps],  # type: ignore[attr-defined]
            "results": [[float(r) for r in rs] for rs in evaluations.evaluations_results],  # type: ignore[attr-defined]
            "seconds": self.seconds(),
            "started": self.started,
        }
        (staged / self.STATE).write_text(json.dumps(state))  # last: it is what makes next/ complete
        self._swap_in(self.folder)
        return True


def _make_env(spec: RunSpec) -> Any:
    import gymnasium as gym
    from stable_baselines3.common.monitor import Monitor

    import sb3_mib  # noqa: F401  (registers the sb3_mib/ ids in a fresh Ray worker)

    return Monitor(gym.make(spec.task, **spec.env_kwargs))


def run_one(
    spec: RunSpec,
    progress_bar: bool = False,
    checkpoint_dir: str | Path | None = None,
    keep_checkpoint: bool = False,
    zero_shot: ZeroShot | None = None,
    return_model: bool = False,
) -> dict[str, Any]:
    """Train and evaluate one run.

    :param spec: the run
    :param progress_bar: show SB3's progress bar
    :param checkpoint_dir: checkpoint the run there after every evaluation (:class:`RunCheckpoint`) and resume from
        the checkpoint found there
    :param keep_checkpoint: leave the checkpoint when the run finishes (:func:`run_grid` removes it only once the
        result is written); by default it is removed
    :param zero_shot: also evaluate the final model zero-shot (result key ``zero_shot``, :func:`zero_shot_returns`)
    :param return_model: add the final model's zip file as bytes (result key ``model_zip``), so that a Ray worker
        sends it to the driver with the result
    :return: ``spec``, ``env_steps`` (the evaluation points), ``returns`` (``eval_episodes`` returns per point),
        ``train_seconds`` (wall time of ``learn``, evaluations included, summed over resumed segments),
        ``agent_steps``, ``resumed_from`` (agent steps; 0 for a run trained in one go), ``started`` (Unix time
        the run first started), ``finished`` (Unix time) and ``torch_threads``
    :raises ValueError: for a spec that :meth:`RunSpec.check` refuses, or a checkpoint made by another spec
    """
    from stable_baselines3.common.vec_env import DummyVecEnv

    from sb3_mib.baselines.registry import contender_kwargs, make

    spec.check()
    repeat = spec.action_repeat
    folder = Path(checkpoint_dir) if checkpoint_dir is not None else None
    found = RunCheckpoint.latest(folder) if folder is not None else None
    eval_env = DummyVecEnv([lambda: _make_env(spec)])
    eval_env.seed(spec.seed + 10_000)
    history, seconds_before, started_first = None, 0.0, None
    if found is not None:
        path, state = found
        if state["spec"] != spec.identity():
            raise ValueError(
                f"the checkpoint in {folder} was made by a different spec ({state['spec']}); delete that folder, "
                "or run the grid with --overwrite (overwrite=True), which removes checkpoints of other specs"
            )
        path = RunCheckpoint.settle(folder, path)  # type: ignore[arg-type]
        algorithm, _ = contender_kwargs(spec.method)
        model = algorithm.load(path / RunCheckpoint.MODEL, env=_make_env(spec), device=spec.device)  # type: ignore[operator]
        model.load_replay_buffer(path / RunCheckpoint.BUFFER)  # type: ignore[attr-defined, operator]
        history, seconds_before, started_first = (state["timesteps"], state["results"]), state["seconds"], state["started"]
    else:
        model = make(spec.method, _make_env(spec), seed=spec.seed, device=spec.device, **spec.overrides)
    resumed_from = int(model.num_timesteps)
    checkpoint = RunCheckpoint(folder, spec, seconds_before, started_first) if folder is not None else None
    # EvalCallback keeps the episode returns only when it also writes them; its file is not needed (the result is).
    with tempfile.TemporaryDirectory() as scratch:
        evaluations = EvalFromStart(
            eval_env,
            history,
            n_eval_episodes=spec.eval_episodes,
            eval_freq=spec.eval_every // repeat,
            log_path=scratch,
            callback_after_eval=checkpoint,
        )
        started, start = time.time(), time.perf_counter()
        started_first = started if started_first is None else started_first
        model.learn(
            total_timesteps=spec.env_steps // repeat - resumed_from,
            callback=evaluations,
            progress_bar=progress_bar,
            reset_num_timesteps=resumed_from == 0,
        )
        seconds = time.perf_counter() - start
    model.env.close()  # type: ignore[union-attr]
    eval_env.close()
    extra: dict[str, Any] = {}
    if zero_shot is not None:
        try:
            extra["zero_shot"] = zero_shot_returns(model, spec, zero_shot)
        except Exception as error:  # the trained model must not be lost with it
            # A worker may lack the video folder or a renderer: the result keeps its model, and run_grid evaluates
            # the saved model zero-shot again in the driver.
            extra["zero_shot_error"] = f"{type(error).__name__}: {error}"
    if return_model:
        buffer = io.BytesIO()
        model.save(buffer)
        extra["model_zip"] = buffer.getvalue()
    if folder is not None and not keep_checkpoint:
        shutil.rmtree(folder, ignore_errors=True)
    return {
        **extra,
        "spec": spec.to_dict(),
        "env_steps": [int(t) * repeat for t in evaluations.evaluations_timesteps],
        "returns": [[float(r) for r in episode_returns] for episode_returns in evaluations.evaluations_results],
        "train_seconds": seconds_before + seconds,
        "agent_steps": int(model.num_timesteps),
        "resumed_from": resumed_from,
        "started": started_first,
        "finished": started + seconds,
        "torch_threads": th.get_num_threads(),
    }


def random_policy_returns(task: str, env_kwargs: dict[str, Any], episodes: int = 10, seed: int = 0) -> list[float]:
    """Returns of uniformly random actions on ``task``: the floor a trained run must clear.

    :param task: env id
    :param env_kwargs: options of ``gymnasium.make``
    :param episodes: episodes to run
    :param seed: seed of the env and of the action sampling
    """
    env = _make_env(RunSpec("random", task, seed, 1, 1, env_kwargs=env_kwargs))
    env.action_space.seed(seed)
    returns = []
    for episode in range(episodes):
        env.reset(seed=seed + episode)
        total, done = 0.0, False
        while not done:
            _, reward, terminated, truncated, _ = env.step(env.action_space.sample())
            total += float(reward)
            done = terminated or truncated
        returns.append(total)
    env.close()
    return returns


# ---------------------------------------------------------------------------------------------------------------------
# Running a grid: in this process, or one Ray task per run.


def _ray_runner(
    ray_address: str | None, ray_local: int | None, cpus_per_run: float, gpus_per_run: float
) -> Callable[..., Iterable[dict[str, Any]]]:
    try:
        import ray
    except ImportError as error:
        raise ImportError('Ray is an optional extra: pip install "sb3-mib[ray]" (or pip install ray)') from error
    if not ray.is_initialized():
        if ray_address is not None:
            ray.init(address=ray_address)
        else:
            ray.init(num_cpus=ray_local, include_dashboard=False, logging_level=logging.WARNING)
    if gpus_per_run > 0 and not ray.cluster_resources().get("GPU"):
        raise ValueError(
            f"gpus_per_run={gpus_per_run} (--gpus-per-run), but the Ray cluster has no GPU: its runs would never "
            "start. Pass --gpus-per-run 0 to train on CPUs."
        )
    remote_run = ray.remote(num_cpus=cpus_per_run, num_gpus=gpus_per_run)(run_one)

    def results(
        specs: list[RunSpec], checkpoint_dir: Callable[[RunSpec], str | None], zero_shot: ZeroShot | None
    ) -> Iterable[dict[str, Any]]:
        pending = [remote_run.remote(spec, False, checkpoint_dir(spec), True, zero_shot, True) for spec in specs]
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            yield ray.get(done[0])  # a failed run raises here with its traceback

    return results


def run_grid(
    specs: Sequence[RunSpec],
    folder: str | Path,
    ray_address: str | None = None,
    ray_local: int | None = None,
    cpus_per_run: float = 1.0,
    gpus_per_run: float = 0.0,
    overwrite: bool = False,
    progress_bar: bool = False,
    checkpoints: bool | None = None,
    zero_shot: ZeroShot | None = None,
    log: Callable[[str], None] = print,
) -> list[dict[str, Any]]:
    """Run every spec not yet written under ``folder`` and return all results (old and new).

    Each run's final model is written beside its result (``seed_<s>.zip``, before the result, so that a result
    always has its model).

    :param specs: the grid
    :param folder: the grid's folder; each run goes to ``folder / spec.relative_path``
    :param ray_address: run on this Ray cluster (``"auto"``: the one this machine belongs to)
    :param ray_local: start a local Ray with this many CPUs and run there
    :param cpus_per_run: CPUs Ray reserves for each run
    :param gpus_per_run: GPUs Ray reserves for each run (fractions share a GPU); Ray hides the GPUs from a run
        that reserves none, so a GPU grid on Ray needs this
    :param overwrite: rerun specs whose result exists (the result and its checkpoint are removed first), and drop
        checkpoints made by other specs
    :param progress_bar: SB3's progress bar (in-process runs only)
    :param checkpoints: checkpoint each run after every evaluation under ``folder / "checkpoints"`` and resume an
        interrupted run from there. Default: on, except on a cluster (``ray_address``), where a worker writes to
        the driver's path and resuming needs a file system that every node shares
    :param zero_shot: evaluate every run zero-shot after training. A written run whose zero-shot results are
        missing or were made with other settings is evaluated from its saved final model (in this process), not
        retrained
    :param log: where progress lines go
    :raises ValueError: when a written result was made by a different spec (change ``folder`` or pass ``overwrite``),
        for a spec :meth:`RunSpec.check` refuses, for both ``ray_address`` and ``ray_local``, or when a written run
        needs a zero-shot evaluation but has no saved model (rerun it with ``overwrite``)
    """
    if ray_address is not None and ray_local is not None:
        raise ValueError("give either ray_address (an existing cluster) or ray_local (a local Ray with N CPUs), not both")
    folder = Path(folder)
    names = [str(spec.relative_path) for spec in specs]
    if len(set(names)) != len(names):
        raise ValueError("the grid holds the same (method, task, seed) twice")
    for spec in specs:
        spec.check()  # before any run starts, not after the first one ends
    if zero_shot is not None:
        zero_shot.check()
    if checkpoints is None:
        checkpoints = ray_address is None

    def checkpoint_path(spec: RunSpec) -> Path:
        return (folder / "checkpoints" / spec.relative_path.with_suffix("")).resolve()

    def checkpoint_dir(spec: RunSpec) -> str | None:
        return str(checkpoint_path(spec)) if checkpoints else None

    def model_path(spec: RunSpec) -> Path:
        return folder / spec.relative_path.with_suffix(".zip")

    todo, to_evaluate = [], []
    for spec in specs:  # every conflict is settled here, before any run starts
        path = folder / spec.relative_path
        if path.is_file():
            written_result = json.loads(path.read_text())
            written = RunSpec(**written_result["spec"]).identity()
            if not overwrite:
                if written != spec.identity():
                    raise ValueError(
                        f"{path} was made by a different spec ({written}); use another folder, or overwrite=True "
                        "(--overwrite) to rerun it"
                    )
                if zero_shot is not None and written_result.get("zero_shot", {}).get("key") != zero_shot.key():
                    if not model_path(spec).is_file():
                        raise ValueError(
                            f"{path} has no zero-shot results for these settings and no saved final model "
                            f"({model_path(spec).name}) to evaluate: rerun it with overwrite=True (--overwrite), or "
                            "leave the zero-shot evaluation out (--no-zero-shot)"
                        )
                    to_evaluate.append(spec)
                continue
            # Rerun: the old result, model and checkpoint go now, so an interrupted rerun resumes from its own checkpoint.
            path.unlink()
            model_path(spec).unlink(missing_ok=True)
            shutil.rmtree(checkpoint_path(spec), ignore_errors=True)
        found = RunCheckpoint.latest(checkpoint_path(spec)) if checkpoints else None
        if found is not None and found[1]["spec"] != spec.identity():
            if not overwrite:
                raise ValueError(
                    f"the checkpoint in {checkpoint_path(spec)} was made by a different spec ({found[1]['spec']}); "
                    "delete that folder, or pass overwrite=True (--overwrite), which removes checkpoints of other specs"
                )
            shutil.rmtree(checkpoint_path(spec), ignore_errors=True)
        todo.append(spec)
    log(f"{len(specs) - len(todo)} of {len(specs)} runs already done in {folder}; running {len(todo)}")

    if (ray_address is None and ray_local is None) or not todo:
        results: Iterable[dict[str, Any]] = (
            run_one(spec, progress_bar, checkpoint_dir(spec), True, zero_shot, True) for spec in todo
        )
    else:
        results = _ray_runner(ray_address, ray_local, cpus_per_run, gpus_per_run)(todo, checkpoint_dir, zero_shot)
    for result in results:
        spec = RunSpec(**result["spec"])
        path = folder / spec.relative_path
        path.parent.mkdir(parents=True, exist_ok=True)
        _write_atomically(model_path(spec), result.pop("model_zip"))  # before the result: a result has its model
        _write_atomically(path, json.dumps(result, indent=1).encode())
        if checkpoints:
            shutil.rmtree(checkpoint_path(spec), ignore_errors=True)  # only now: the result is safe on disk
        final = float(np.mean(result["returns"][-1]))
        log(f"done {spec.relative_path.parent}/{path.name}: final return {final:.1f}, {result['train_seconds']:.0f} s")
        if zero_shot is not None and "zero_shot" not in result:
            log(f"zero-shot evaluation failed in the run ({result.get('zero_shot_error')}); evaluating its saved model here")
            to_evaluate.append(spec)
    for spec in to_evaluate:  # finished before zero-shot results were asked for: evaluate the saved model
        path = folder / spec.relative_path
        result = json.loads(path.read_text())
        result["zero_shot"] = zero_shot_returns(load_final_model(spec, model_path(spec)), spec, zero_shot)  # type: ignore[arg-type]
        result.pop("zero_shot_error", None)
        _write_atomically(path, json.dumps(result, indent=1).encode())
        log(f"zero-shot {spec.relative_path.parent}/{path.name} from its saved model: {result['zero_shot']['seconds']:.0f} s")
    return [json.loads((folder / spec.relative_path).read_text()) for spec in specs]


def _write_atomically(path: Path, data: bytes) -> None:
    """Write ``path`` whole or not at all: a crash mid-write leaves no half file to be taken for a finished one."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    tmp.replace(path)


# ---------------------------------------------------------------------------------------------------------------------
# Summaries: the paper's table (final return, mean +- s.e. across seeds), IQM with a 95% CI, learning curves.


def final_scores(results: Sequence[dict[str, Any]]) -> dict[str, dict[str, list[float]]]:
    """task -> method -> each seed's final score (the mean return of its last evaluation), in seed order."""
    scores: dict[str, dict[str, list[tuple[int, float]]]] = {}
    for result in results:
        spec = result["spec"]
        scores.setdefault(spec["task"], {}).setdefault(spec["method"], []).append(
            (spec["seed"], float(np.mean(result["returns"][-1])))
        )
    return {task: {m: [s for _, s in sorted(runs)] for m, runs in by_method.items()} for task, by_method in scores.items()}


def _label(method: str) -> str:
    from sb3_mib.baselines.registry import CONTENDERS

    return CONTENDERS[method].label if method in CONTENDERS else method


def _mean_se(values: Sequence[float]) -> str:
    array = np.asarray(values, dtype=np.float64)
    if len(array) < 2:
        return _fmt(float(array.mean()))
    return f"{_fmt(float(array.mean()))} ± {_fmt(float(array.std(ddof=1) / math.sqrt(len(array))))}"


def paper_table(
    results: Sequence[dict[str, Any]], methods: Sequence[str], random_returns: dict[str, list[float]] | None = None
) -> str:
    """The paper's table: one row per task, one column per method, final return as mean ± s.e. across seeds.

    :param results: run results
    :param methods: column order
    :param random_returns: task -> a random policy's episode returns (an extra column, mean ± s.e. across episodes)
    """
    scores = final_scores(results)
    header = ["task", *(_label(m) for m in methods)] + (["random policy"] if random_returns else [])
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for task, by_method in scores.items():
        cells = [task.removeprefix("sb3_mib/")] + [_mean_se(by_method[m]) if m in by_method else "-" for m in methods]
        if random_returns:
            cells.append(_mean_se(random_returns[task]) if task in random_returns else "-")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def iqm_table(results: Sequence[dict[str, Any]], methods: Sequence[str], reps: int = 2000) -> str:
    """IQM of the final scores with a 95% stratified-bootstrap CI, per task and over all tasks (rliable's method).

    The all-tasks row pools each method's runs of every task (one column per task, resampled within it); it is
    left out when the methods' tasks or seed counts differ.
    """
    scores = final_scores(results)
    header = ["task", *(_label(m) for m in methods)]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]

    def cell(values: np.ndarray) -> str:
        low, high = stratified_bootstrap_ci(values, reps=reps)
        return f"{_fmt(interquartile_mean(values))} [{_fmt(low)}, {_fmt(high)}]"

    for task, by_method in scores.items():
        row = [task.removeprefix("sb3_mib/")]
        row += [cell(np.asarray(by_method[m])) if m in by_method else "-" for m in methods]
        lines.append("| " + " | ".join(row) + " |")
    if len(scores) > 1:
        row = ["all tasks"]
        for method in methods:
            columns = [by_method.get(method) for by_method in scores.values()]
            same_shape = all(c is not None for c in columns) and len({len(c) for c in columns if c is not None}) == 1
            row.append(cell(np.asarray(columns, dtype=np.float64).T) if same_shape else "-")
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


def plot_curves(
    results: Sequence[dict[str, Any]],
    methods: Sequence[str],
    folder: str | Path,
    prefix: str,
    label: str = "",
    random_returns: dict[str, list[float]] | None = None,
) -> list[Path]:
    """One PNG per task: each method's mean evaluation return and 95% bootstrap band across seeds, x in env steps.

    :param label: added to each title (the profile)
    :param random_returns: task -> a random policy's returns, drawn as a dashed line at their mean
    :return: the files written (``folder / f"{prefix}_{task}.png"``)
    """
    from sb3_mib.plots import plot

    by_task: dict[str, dict[str, list[tuple[np.ndarray, np.ndarray]]]] = {}
    for result in results:
        curve = (np.asarray(result["env_steps"], dtype=np.float64), np.asarray(result["returns"]).mean(axis=1))
        by_task.setdefault(result["spec"]["task"], {}).setdefault(result["spec"]["method"], []).append(curve)
    written = []
    for task, by_method in by_task.items():
        panels = {"return": {_label(m): by_method[m] for m in methods if m in by_method}}
        output = Path(folder) / f"{prefix}_{env_folder_name(task).removeprefix('sb3_mib-')}.png"
        episodes = next(len(r["returns"][0]) for r in results if r["spec"]["task"] == task)
        title = f"{task.removeprefix('sb3_mib/')} ({f'{label}, ' if label else ''}{episodes} eval episodes)"
        random = (random_returns or {}).get(task)
        plot(panels, title, output, references={"random policy": float(np.mean(random))} if random else None)
        written.append(output)
    return written


# ---------------------------------------------------------------------------------------------------------------------
# Zero-shot robustness: the paper's Tables 2 (methods under white noise and natural backgrounds) and 3 (MIB's
# ablations with and without noise), and the return against the noise level.


def zero_shot_scores(results: Sequence[dict[str, Any]]) -> dict[str, dict[str, dict[str, list[float]]]]:
    """task -> method -> condition -> each seed's score (its mean zero-shot return), in seed order.

    Runs without zero-shot results are left out.
    """
    scores: dict[str, dict[str, dict[str, list[tuple[int, float]]]]] = {}
    for result in results:
        if "zero_shot" not in result:
            continue
        spec = result["spec"]
        by_condition = scores.setdefault(spec["task"], {}).setdefault(spec["method"], {})
        for condition, returns in result["zero_shot"]["returns"].items():
            by_condition.setdefault(condition, []).append((spec["seed"], float(np.mean(returns))))
    return {
        task: {m: {c: [s for _, s in sorted(runs)] for c, runs in by_c.items()} for m, by_c in by_method.items()}
        for task, by_method in scores.items()
    }


def relative_returns(perturbed: Sequence[float], clean: Sequence[float]) -> list[float]:
    """Each seed's perturbed score over its clean score (NaN where the clean score is not positive).

    Both come from the same zero-shot episodes, so the ratio isolates what the perturbation costs; it is what
    "more robust" means when methods differ in clean return.
    """
    return [p / c if c > 0 else math.nan for p, c in zip(perturbed, clean, strict=True)]


def _stats(values: Sequence[float], reps: int) -> dict[str, Any]:
    """:func:`sb3_mib.evaluate.summarize` of the defined values (a ratio is NaN for a seed whose clean score is not
    positive); ``n`` counts the seeds they cover, ``values`` keeps them all."""
    array = np.asarray(values, dtype=np.float64)
    finite = array[np.isfinite(array)]
    stats: dict[str, Any] = {"values": [float(v) for v in array], "n": len(finite)}
    if len(finite) == 0:
        return {**stats, "mean": math.nan, "se": math.nan, "iqm": math.nan, "ci": [math.nan, math.nan]}
    summary = summarize(finite.tolist(), reps=reps)
    return {**stats, "mean": summary["mean"], "se": summary["se"], "iqm": summary["iqm"], "ci": summary["iqm_ci"]}


def robustness_summary(
    results: Sequence[dict[str, Any]], methods: Sequence[str], conditions: Sequence[str], reps: int = 2000
) -> dict[str, dict[str, dict[str, dict[str, Any]]]]:
    """task -> method -> condition -> statistics across seeds, for the reports.

    Each condition has ``values`` (the seeds' scores), ``mean``, ``se``, ``iqm`` and ``ci`` (the IQM's 95%
    stratified-bootstrap interval); each perturbed condition also has ``relative``, the same statistics of
    :func:`relative_returns` against the clean condition.

    :param conditions: condition names, :data:`sb3_mib.evaluate.CLEAN` first
    """
    summary: dict[str, dict[str, dict[str, dict[str, Any]]]] = {}
    for task, by_method in zero_shot_scores(results).items():
        for method in methods:
            if method not in by_method:
                continue
            scores = by_method[method]
            cells = summary.setdefault(task, {}).setdefault(method, {})
            for condition in conditions:
                cells[condition] = _stats(scores[condition], reps)
                if condition != CLEAN:
                    cells[condition]["relative"] = _stats(relative_returns(scores[condition], scores[CLEAN]), reps)
    return summary


def condition_label(condition: str) -> str:
    """A column heading: ``clean``, ``white noise std 0.1``, ``natural backgrounds``."""
    if condition.startswith("white_noise_"):
        return f"white noise std {condition.removeprefix('white_noise_')}"
    return condition.replace("_", " ")


def _cell(stats: dict[str, Any], key: str, ratio: bool = False) -> str:
    """``mean ± s.e.`` (``key="mean"``) or ``IQM [low, high]`` (``"iqm"``), ratios to 2 decimals; ``(n of N)`` when
    some seeds have no value; ``-`` when none has."""
    fmt = (lambda value: f"{value:.2f}") if ratio else _fmt
    if math.isnan(stats["mean"]):
        return "-"
    if key == "iqm":
        text = f"{fmt(stats['iqm'])} [{fmt(stats['ci'][0])}, {fmt(stats['ci'][1])}]"
    else:
        text = fmt(stats["mean"]) if math.isnan(stats["se"]) else f"{fmt(stats['mean'])} ± {fmt(stats['se'])}"
    missing = len(stats["values"]) - stats["n"]
    return f"{text} ({stats['n']} of {len(stats['values'])} seeds)" if missing else text


def robustness_table(summary: dict[str, dict[str, dict[str, dict[str, Any]]]], conditions: Sequence[str]) -> str:
    """Two Markdown tables of :func:`robustness_summary`, one row per task and method: mean ± s.e. across seeds of
    each condition and of each perturbed condition's relative return (perturbed / clean, the seeds' ratios), then the
    same columns as IQMs with their 95% stratified-bootstrap CIs. A ratio a seed lacks (clean score not positive) is
    left out, and the cell says over how many seeds it is."""
    perturbed = [c for c in conditions if c != CLEAN]
    header = [
        "task",
        "method",
        *(condition_label(c) for c in conditions),
        *(f"relative, {condition_label(c)}" for c in perturbed),
    ]
    means = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    iqms = list(means)
    for task, by_method in summary.items():
        for method, cells in by_method.items():
            row = [task.removeprefix("sb3_mib/"), _label(method)]
            for lines, key in ((means, "mean"), (iqms, "iqm")):
                values = [_cell(cells[c], key) for c in conditions]
                values += [_cell(cells[c]["relative"], key, ratio=True) for c in perturbed]
                lines.append("| " + " | ".join([*row, *values]) + " |")
    return (
        "\n".join(means) + "\n\nIQM across seeds, with its 95% stratified-bootstrap confidence interval:\n\n" + "\n".join(iqms)
    )


def plot_robustness(
    results: Sequence[dict[str, Any]], methods: Sequence[str], folder: str | Path, zero_shot: ZeroShot, label: str = ""
) -> list[Path]:
    """One PNG per task: return against the white-noise level (0 = clean) per method with 95% bands across seeds,
    and beside it the relative return (each seed's perturbed over its clean score).

    :return: the files written (``folder / f"robustness_{task}.png"``)
    """
    from sb3_mib.plots import plot

    sigmas = np.asarray([0.0, *zero_shot.noise_stds])
    names = [CLEAN, *(noise_condition_name(std) for std in zero_shot.noise_stds)]
    written = []
    for task, by_method in zero_shot_scores(results).items():
        absolute: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {}
        relative: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {}
        for method in methods:
            if method not in by_method:
                continue
            scores = np.asarray([by_method[method][name] for name in names])  # (levels, seeds)
            absolute[_label(method)] = [(sigmas, column) for column in scores.T]
            ratios = np.asarray([relative_returns(row, scores[0]) for row in scores])
            relative[_label(method)] = [(sigmas, column) for column in ratios.T]
        output = Path(folder) / f"robustness_{env_folder_name(task).removeprefix('sb3_mib-')}.png"
        title = f"{task.removeprefix('sb3_mib/')} ({f'{label}, ' if label else ''}{zero_shot.episodes} episodes, zero-shot)"
        panels = {"return": absolute, "relative return (perturbed / clean)": relative}
        ylabels = {"relative return (perturbed / clean)": "ratio"}
        plot(panels, title, output, xlabel="proprio white-noise std", ylabels=ylabels, markers=True)
        written.append(output)
    return written
