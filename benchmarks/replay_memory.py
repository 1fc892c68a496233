"""Replay memory and sample() time: FrameStackReplayBuffer against SB3's DictReplayBuffer (issue 5).

Both buffers are built at ``--capacity`` transitions (default 10K) with the paper's observation (image 9x84x84 uint8 =
3 stacked RGB frames, proprio 20 float32, action 6), filled completely with the same synthetic stream (episodes of
``--episode-length`` agent steps: 500 is a 1000-step DMC episode at action repeat 2), and measured:

- bytes: the sum of ``nbytes`` of the buffer's numpy arrays (allocated bytes; SB3's ``np.zeros`` is lazily backed by
  the OS, so RSS would understate it), divided by the capacity and extrapolated linearly to 100K and 1M. Both layouts
  are linear in the capacity (ours up to a constant of one episode's first stack), and the exact figure of ours
  from :func:`sb3_mib.buffers.frame_stack_memory_bytes` is printed beside the extrapolation.
- sample(): seconds per call at batch 128 and 512, median over interleaved rounds (the machine may be shared).

Run: ``python benchmarks/replay_memory.py`` (writes ``benchmarks/results/replay_memory.json``).
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import stable_baselines3
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import DictReplayBuffer

from sb3_mib.buffers import FrameStackReplayBuffer, frame_stack_memory_bytes, replay_buffer_nbytes

FRAME_STACK, FRAME_SHAPE, PROPRIO, ACTION = 3, (3, 84, 84), 20, 6


def paper_spaces() -> tuple[spaces.Dict, spaces.Box]:
    """The paper's observation and action spaces (walker: proprio 20, action 6)."""
    image = spaces.Box(0, 255, (FRAME_STACK * FRAME_SHAPE[0], *FRAME_SHAPE[1:]), np.uint8)
    proprio = spaces.Box(-np.inf, np.inf, (PROPRIO,), np.float32)
    return spaces.Dict({"image": image, "proprio": proprio}), spaces.Box(-1, 1, (ACTION,), np.float32)


def fill(buffers: list, n_steps: int, episode_length: int, seed: int = 0) -> float:
    """
    Add ``n_steps`` transitions of one env to every buffer, frames stacked oldest first, reset stack = copies.

    :param buffers: buffers to fill with the same stream
    :param n_steps: transitions
    :param episode_length: steps per episode (termination and truncation alternate)
    :param seed: RNG seed
    :return: seconds per add of the first buffer
    """
    rng = np.random.default_rng(seed)
    pool = rng.integers(0, 256, (257, *FRAME_SHAPE), dtype=np.uint8)  # frames drawn from a pool: filling stays quick
    add_time = 0.0
    stack = np.repeat(pool[:1], FRAME_STACK, axis=0)
    proprio = rng.normal(size=(1, PROPRIO)).astype(np.float32)
    for step in range(n_steps):
        end = (step + 1) % episode_length == 0
        next_stack = np.concatenate([stack[1:], pool[(step + 1) % len(pool)][None]])
        args = (
            {"image": stack.reshape(1, -1, *FRAME_SHAPE[1:]), "proprio": proprio},
            {
                "image": next_stack.reshape(1, -1, *FRAME_SHAPE[1:]),
                "proprio": rng.normal(size=(1, PROPRIO)).astype(np.float32),
            },
            rng.uniform(-1, 1, (1, ACTION)).astype(np.float32),
            rng.normal(size=1).astype(np.float32),
            np.array([end]),
            [{"TimeLimit.truncated": end and (step // episode_length) % 2 == 1}],
        )
        for i, buffer in enumerate(buffers):
            start = time.perf_counter()
            buffer.add(*args)
            if i == 0:
                add_time += time.perf_counter() - start
        stack = np.repeat(pool[(step + 2) % len(pool)][None], FRAME_STACK, axis=0) if end else next_stack
        proprio = args[1]["proprio"]
    return add_time / n_steps


def time_sample(sample: Callable[[int], object], batch_size: int, calls: int) -> float:
    """
    :return: seconds per call
    """
    start = time.perf_counter()
    for _ in range(calls):
        sample(batch_size)
    return (time.perf_counter() - start) / calls


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--capacity", type=int, default=10_000, help="transitions actually allocated and filled")
    parser.add_argument("--episode-length", type=int, default=500, help="agent steps per episode")
    parser.add_argument("--rounds", type=int, default=7, help="interleaved timing rounds (median reported)")
    parser.add_argument("--calls", type=int, default=30, help="sample() calls per round")
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "replay_memory.json")
    args = parser.parse_args()

    obs_space, action_space = paper_spaces()
    ours = FrameStackReplayBuffer(args.capacity, obs_space, action_space, device="cpu", frame_stack=FRAME_STACK)
    ref = DictReplayBuffer(args.capacity, obs_space, action_space, device="cpu")
    add_seconds = fill([ours, ref], args.capacity, args.episode_length)
    assert ours.full and ref.full and ours.valid_size() == args.capacity

    memory: dict[str, dict[str, float]] = {}
    for name, buffer in (("FrameStackReplayBuffer", ours), ("DictReplayBuffer", ref)):
        per_transition = replay_buffer_nbytes(buffer) / args.capacity
        memory[name] = {
            "bytes_per_transition": per_transition,
            **{f"GB_at_{n}": per_transition * n / 1e9 for n in (100_000, 1_000_000)},
        }
    for n in (100_000, 1_000_000):
        memory["FrameStackReplayBuffer"][f"GB_at_{n}_exact_layout"] = (
            frame_stack_memory_bytes(n, obs_space, action_space) / 1e9
        )

    # Warm up, then interleave the two buffers round by round so that a shared CPU hurts both alike
    timings: dict[int, dict[str, list[float]]] = {
        b: {"FrameStackReplayBuffer": [], "DictReplayBuffer": []} for b in (128, 512)
    }
    for batch_size in timings:
        ours.sample(batch_size), ref.sample(batch_size)
    for _ in range(args.rounds):
        for batch_size, per_buffer in timings.items():
            per_buffer["FrameStackReplayBuffer"].append(time_sample(ours.sample, batch_size, args.calls))
            per_buffer["DictReplayBuffer"].append(time_sample(ref.sample, batch_size, args.calls))
    sample_time = {str(b): {name: float(np.median(t)) for name, t in per_buffer.items()} for b, per_buffer in timings.items()}

    print(f"capacity built and filled: {args.capacity} transitions (1 env, episodes of {args.episode_length} steps)")
    print(f"{'':26}{'bytes/transition':>18}{'GB at 100K':>12}{'GB at 1M':>10}")
    for name, m in memory.items():
        print(f"{name:26}{m['bytes_per_transition']:>18,.0f}{m['GB_at_100000']:>12.3f}{m['GB_at_1000000']:>10.2f}")
    ratio = memory["DictReplayBuffer"]["bytes_per_transition"] / memory["FrameStackReplayBuffer"]["bytes_per_transition"]
    exact = memory["FrameStackReplayBuffer"]
    print(f"memory: DictReplayBuffer / FrameStackReplayBuffer = {ratio:.2f}x")
    print(
        f"FrameStackReplayBuffer exact layout: {exact['GB_at_100000_exact_layout']:.3f} GB at 100K, "
        f"{exact['GB_at_1000000_exact_layout']:.2f} GB at 1M (extrapolation above is linear from {args.capacity})"
    )
    print(f"add(): {add_seconds * 1e6:.0f} us per transition (FrameStackReplayBuffer)")
    for b, t in sample_time.items():
        ours_t, ref_t = t["FrameStackReplayBuffer"], t["DictReplayBuffer"]
        print(
            f"sample({b}): FrameStackReplayBuffer {ours_t * 1e3:.2f} ms, DictReplayBuffer {ref_t * 1e3:.2f} ms, "
            f"ratio {ours_t / ref_t:.2f}x (median of {args.rounds} rounds of {args.calls} calls)"
        )

    results = {
        "command": "python benchmarks/replay_memory.py "
        + " ".join(f"--{k.replace('_', '-')} {v}" for k, v in vars(args).items() if k != "out"),
        "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "machine": {
            "cpu": platform.processor() or platform.machine(),
            "torch_threads": th.get_num_threads(),
            "python": platform.python_version(),
            "numpy": np.__version__,
            "torch": th.__version__,
            "stable_baselines3": stable_baselines3.__version__,
        },
        "observation": {
            "image": [9, 84, 84],
            "image_dtype": "uint8",
            "frame_stack": FRAME_STACK,
            "proprio": PROPRIO,
            "proprio_dtype": "float32",
            "action": ACTION,
        },
        "capacity_built": args.capacity,
        "extrapolation": "bytes = sum of the filled buffer's numpy nbytes / capacity_built * N (linear); "
        "exact_layout = frame_stack_memory_bytes(N) without allocating",
        "memory": memory,
        "memory_ratio_dict_over_ours": ratio,
        "add_seconds_per_transition": add_seconds,
        "sample_seconds_per_call": sample_time,
        "sample_time_ratio_ours_over_dict": {
            b: t["FrameStackReplayBuffer"] / t["DictReplayBuffer"] for b, t in sample_time.items()
        },
        "targets": {"GB_at_100000_max": 2.2, "memory_ratio_min": 5.5, "sample_time_ratio_max": 1.2},
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
