"""Gradient steps per second of MIB SAC against its ablation and stock SB3 SAC, side by side in one run.

Variants, all at the paper's batch (128) and observation (9x84x84 uint8 image + 20-d proprio, 6-d action):
  (a) sb3_mib.SAC("MIBPolicy")                      the full MIB update
  (b) sb3_mib.SAC("MIBPolicy", mib_loss=False)      the Non-Loss ablation: the same SAC, no MIB objective
  (c) stable_baselines3.SAC("MultiInputPolicy")     stock SB3, NatureCNN extractors
  (d) stable_baselines3.SAC(..., features_extractor_class=MIBExtractor)   stock SB3 on the same encoder
Targets: (a)/(b) <= 1.3 and (a) at least 1.25x faster than (d).

With ``--compile`` it measures instead each method eager against ``compile=True`` (docs/performance.md#compile), for
MIB, Non-Loss and the baselines (``--methods``); the target on CPU is compiled / eager >= 1.1 for MIB, on a GPU >= 10x
the eager path. It also reports the compile time (the first two gradient steps: both variants of the step).

    python benchmarks/update_throughput.py            # CPU: 5 rounds x 5 timed steps per variant
    python benchmarks/update_throughput.py --steps 200 --device cuda
    python benchmarks/update_throughput.py --compile --device cpu --methods mib,mib_non_loss
    python benchmarks/update_throughput.py --actor-pass
    python benchmarks/update_throughput.py --precision fp32 bf16            # every method, eager
    python benchmarks/update_throughput.py --precision fp32 bf16 --compile  # and each one compiled

With ``--precision`` it measures each method (``--methods``) in each precision
(docs/performance.md#mixed-precision-bf16), eager and, with ``--compile``, compiled too. The target on this CPU: MIB
bf16 eager at least 3x MIB fp32 eager, and bf16 compiled faster than bf16 eager. Besides the ratio of the medians it
reports the paired one, the median over rounds of each round's bf16 / fp32 (timed back to back, so that a drift of
the machine's own speed cancels out; this 2-core CPU's fp32 speed moves by 10-20% between runs), with its range; the
3x target is judged on that. It also times a bf16 GEMM (this CPU's matmul peak, as torch reaches it) and MIB's image
encoder alone (forward and backward at the paper's batch), and reports the fraction of that peak the encoder reaches.

With ``--fusion`` it measures the transformer fusion's update against the MLP fusion's
(docs/methods/mib.md#the-transformer-fusion): MIB against MIB (transformer), and Vanilla SAC against LocoTransformer
(SAC), in the precision ``"auto"`` picks here. The target at the paper's size: MIB (transformer)'s time per step at
most 1.3x MIB's. Besides the ratio of the medians it reports the paired one (each round's two timings back to back).

    python benchmarks/update_throughput.py --fusion --rounds 7

With ``--actor-pass`` it measures the cost of SAC-AE's step order: the actor judged on the encoder as the
critic's step left it, one more forward pass without gradient every actor update, against the order before, where
the actor reused the step's features from before the critic's step (emulated here by handing the actor step those
features), for MIB and Vanilla SAC.

Every variant uses SB3's DictReplayBuffer filled with the same random transitions, so the numbers compare
updates, not buffers. Results go to benchmarks/results/update_throughput.json (update_throughput_compile_<device>.json
with ``--compile``).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import stable_baselines3
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import DictReplayBuffer
from stable_baselines3.common.logger import configure

from sb3_mib import SAC, MIBExtractor, hardware
from sb3_mib.registry import make

COMPILE_METHODS = ("mib", "mib_non_loss", "vanilla_sac", "drq_sac", "db_sac", "mummi_sac")
ACTOR_PASS_METHODS = ("mib", "vanilla_sac")
FUSION_PAIRS = {"mib": "mib_transformer", "vanilla_sac": "locotransformer_sac"}  # MLP fusion -> transformer fusion


class PaperShapedEnv(gym.Env):
    """Spaces of Hurdle Walker (9x84x84 image, 20-d proprio, 6-d action) without any physics: updates only."""

    def __init__(self, image_size: int = 84):
        self.observation_space = spaces.Dict(
            {
                "image": spaces.Box(0, 255, (9, image_size, image_size), np.uint8),
                "proprio": spaces.Box(-np.inf, np.inf, (20,), np.float32),
            }
        )
        self.action_space = spaces.Box(-1, 1, (6,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return self.observation_space.sample(), {}

    def step(self, action):
        return self.observation_space.sample(), 0.0, False, False, {}


def build(variant: str, env: gym.Env, batch_size: int, device: str):
    common = dict(buffer_size=2_000, batch_size=batch_size, learning_starts=0, device=device, seed=0)
    if variant == "a_mib":
        return SAC("MIBPolicy", env, replay_buffer_class=DictReplayBuffer, **common)
    if variant == "b_mib_no_loss":
        return SAC("MIBPolicy", env, mib_loss=False, replay_buffer_class=DictReplayBuffer, **common)
    if variant == "c_sb3_default":
        return stable_baselines3.SAC("MultiInputPolicy", env, **common)
    if variant == "d_sb3_mib_extractor":
        policy_kwargs = {"features_extractor_class": MIBExtractor, "net_arch": [1024, 1024]}
        return stable_baselines3.SAC("MultiInputPolicy", env, policy_kwargs=policy_kwargs, **common)
    if variant.count("/") == 2:  # method/precision/mode
        name, precision, mode = variant.split("/")
        return make(name, env, replay_buffer_class=DictReplayBuffer, compile=mode == "compiled", precision=precision, **common)
    if variant.endswith(("/eager", "/compiled")):
        name, mode = variant.split("/")
        return make(name, env, replay_buffer_class=DictReplayBuffer, compile=mode == "compiled", **common)
    if variant.endswith("/fusion"):
        return make(variant.split("/")[0], env, replay_buffer_class=DictReplayBuffer, precision="auto", **common)
    if variant.endswith(("/sac_ae_order", "/previous_order")):
        name, order = variant.split("/")
        model = make(name, env, replay_buffer_class=DictReplayBuffer, **common)
        if order == "previous_order":
            reuse_step_features(model)
        return model
    raise ValueError(variant)


def reuse_step_features(model) -> None:
    """The order before SAC-AE's was adopted: the actor step reads the features the step computed before the critic's step.

    The online encoder remembers its last forward pass with gradient (the step's); its pass without gradient on the
    same observations (the actor step's) returns those features detached instead of running again.
    """
    encoder = model.policy.encoder
    remembered: dict[str, object] = {}
    forward = encoder.forward

    def remembering_forward(observations):
        pointers = tuple(value.data_ptr() for value in observations.values())
        if not th.is_grad_enabled() and remembered.get("pointers") == pointers:
            return remembered["features"].detach()  # type: ignore[union-attr]
        features = forward(observations)
        if th.is_grad_enabled():
            remembered.update(pointers=pointers, features=features)
        return features

    encoder.forward = remembering_forward


def fill(model, env: PaperShapedEnv, n: int, rng: np.random.Generator) -> None:
    image_shape, proprio_dim = env.observation_space["image"].shape, env.observation_space["proprio"].shape[0]
    for _ in range(n):
        obs = {
            "image": rng.integers(0, 256, (1, *image_shape), np.uint8),
            "proprio": rng.standard_normal((1, proprio_dim), np.float32),
        }
        nxt = {
            "image": rng.integers(0, 256, (1, *image_shape), np.uint8),
            "proprio": rng.standard_normal((1, proprio_dim), np.float32),
        }
        model.replay_buffer.add(obs, nxt, rng.uniform(-1, 1, (1, 6)).astype(np.float32), np.zeros(1), np.zeros(1), [{}])


def gemm_peak(dtype: th.dtype, device: str, size: int = 2048, repeats: int = 10) -> float:
    """FLOP/s of a square ``size`` GEMM in ``dtype``: the matmul peak as torch reaches it on this machine."""
    a, b = (th.randn(size, size, device=device, dtype=dtype) for _ in range(2))
    for _ in range(3):
        a @ b
    if device.startswith("cuda"):
        th.cuda.synchronize()
    start = time.perf_counter()
    for _ in range(repeats):
        a @ b
    if device.startswith("cuda"):
        th.cuda.synchronize()
    return 2 * size**3 * repeats / (time.perf_counter() - start)


def encoder_flops(encoder: th.nn.Module, image_shape: tuple[int, ...], batch_size: int) -> float:
    """FLOPs of one forward and backward of an image encoder (convolutions and the head's Linear): the backward is
    the gradient of the weights and of the inputs, but for the first layer's input, which needs none."""
    total, shape = 0.0, image_shape
    for index, layer in enumerate(module for module in encoder.modules() if isinstance(module, th.nn.Conv2d)):
        height = (shape[1] - layer.kernel_size[0]) // layer.stride[0] + 1
        width = (shape[2] - layer.kernel_size[1]) // layer.stride[1] + 1
        forward = 2 * batch_size * layer.out_channels * height * width * layer.in_channels * layer.kernel_size[0] ** 2
        total += forward * (2 if index == 0 else 3)
        shape = (layer.out_channels, height, width)
    linear = next(module for module in encoder.modules() if isinstance(module, th.nn.Linear))
    return total + 3 * 2 * batch_size * linear.in_features * linear.out_features


def time_encoder(precision: str, env: PaperShapedEnv, batch_size: int, device: str, repeats: int = 10) -> tuple[float, float]:
    """Seconds per forward + backward of MIB's image encoder at ``batch_size`` in ``precision``, and its FLOPs."""
    from sb3_mib.nn.encoders import ConvEncoder
    from sb3_mib.nn.precision import autocast, compute_dtype

    encoder = ConvEncoder(env.observation_space["image"]).to(device)
    pixels = th.randint(0, 256, (batch_size, *env.observation_space["image"].shape), dtype=th.uint8, device=device)
    images = pixels.contiguous(memory_format=hardware.image_memory_format()).to(compute_dtype(precision)) / 255.0

    def once() -> None:
        with autocast(precision, device):
            encoder(images).float().sum().backward()

    for _ in range(3):
        once()
    if device.startswith("cuda"):
        th.cuda.synchronize()
    start = time.perf_counter()
    for _ in range(repeats):
        once()
    if device.startswith("cuda"):
        th.cuda.synchronize()
    return (time.perf_counter() - start) / repeats, encoder_flops(encoder, env.observation_space["image"].shape, batch_size)


def time_updates(model, steps: int, batch_size: int) -> float:
    """Gradient steps per second of one ``train(steps)`` call."""
    if model.device.type == "cuda":
        th.cuda.synchronize()
    start = time.perf_counter()
    model.train(gradient_steps=steps, batch_size=batch_size)
    if model.device.type == "cuda":
        th.cuda.synchronize()
    return steps / (time.perf_counter() - start)


def measure(variants: list[str], args: argparse.Namespace, device: str) -> tuple[dict, dict, dict]:
    """Build, fill and warm up every variant, then time them alternately; returns (samples, medians, warm-up seconds)."""
    env, rng = PaperShapedEnv(), np.random.default_rng(0)
    models, warmup_seconds = {}, {}
    for variant in variants:
        models[variant] = build(variant, env, args.batch_size, device)
        models[variant].set_logger(configure(folder=None, format_strings=[]))
        fill(models[variant], env, 4 * args.batch_size, rng)
        start = time.perf_counter()  # with compile=True: both variants of the step compile here
        models[variant].train(gradient_steps=max(args.warmup, 2), batch_size=args.batch_size)
        warmup_seconds[variant] = time.perf_counter() - start
        print(f"{variant:22s} built; warm-up {warmup_seconds[variant]:.1f} s", flush=True)
    # Alternating the variants within each round spreads any load from other processes over all of them.
    samples: dict[str, list[float]] = {variant: [] for variant in models}
    for _ in range(args.rounds):
        for variant, model in models.items():
            samples[variant].append(time_updates(model, args.steps, args.batch_size))
    results = {variant: float(np.median(values)) for variant, values in samples.items()}
    for variant, value in results.items():
        print(f"{variant:22s} {value:8.2f} gradient steps/s  (median of {args.rounds} rounds of {args.steps} steps)")
    return samples, results, warmup_seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=5, help="timed gradient steps per variant and round")
    parser.add_argument("--rounds", type=int, default=5, help="rounds; variants alternate within a round, the median is kept")
    parser.add_argument("--warmup", type=int, default=4, help="untimed steps (compilation, CUDA-graph recording)")
    parser.add_argument("--batch-size", type=int, default=128)
    parser.add_argument("--device", default="auto")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")
    parser.add_argument("--compile", action="store_true", help="eager against compile=True, per method")
    parser.add_argument("--actor-pass", action="store_true", help="SAC-AE's order against the previous one")
    parser.add_argument("--fusion", action="store_true", help="the transformer fusion against the MLP fusion")
    parser.add_argument("--methods", default=",".join(COMPILE_METHODS), help="methods of --compile and --precision")
    parser.add_argument("--precision", nargs="+", choices=["auto", "fp32", "bf16"], default=None, help="precisions to compare")
    parser.add_argument("--tf32", choices=["default", "on", "off"], default="default", help="TF32 matmuls and convs on CUDA")
    parser.add_argument("--output", type=Path, default=None, help="JSON results (default: benchmarks/results/...)")
    args = parser.parse_args()
    if args.tf32 != "default":
        hardware.set_tf32(args.tf32 == "on")
    if args.threads:
        th.set_num_threads(args.threads)
    device = hardware.default_device() if args.device == "auto" else args.device
    if args.precision:  # "auto" is measured as what it resolves to here, and named so
        args.precision = list(dict.fromkeys(hardware.resolve_precision(p, device)[0] for p in args.precision))
    results_dir = Path(__file__).parent / "results"
    report = {
        "benchmark": "update_throughput" + ("_precision" if args.precision else "") + ("_compile" if args.compile else ""),
        "device": hardware.describe(device) + ("" if device.startswith("cuda") else f", {hardware.torch_threads()} threads"),
        "cpu_model": hardware.cpu_model_id() or "not reported",  # two CPUs of one name stay apart
        "batch_size": args.batch_size,
        "timed_steps": args.steps,
        "rounds": args.rounds,
        "tf32": hardware.tf32_enabled(),
        "torch": th.__version__,
        "stable_baselines3": stable_baselines3.__version__,
    }
    if args.precision:
        methods = [name for name in args.methods.split(",") if name]
        modes = ("eager", "compiled") if args.compile else ("eager",)
        variants = [f"{name}/{precision}/{mode}" for name in methods for precision in args.precision for mode in modes]
        samples, results, warmup_seconds = measure(variants, args, device)
        ratios: dict[str, float] = {}
        targets: dict[str, bool] = {}
        paired_ranges: dict[str, tuple[float, float]] = {}
        if {"fp32", "bf16"} <= set(args.precision):
            for name in methods:
                ratios[f"{name} bf16 / fp32 eager"] = results[f"{name}/bf16/eager"] / results[f"{name}/fp32/eager"]
                # Round by round: the two were timed back to back, so a drift of the machine's speed cancels out.
                paired = np.divide(samples[f"{name}/bf16/eager"], samples[f"{name}/fp32/eager"])
                ratios[f"{name} bf16 / fp32 eager, paired"] = float(np.median(paired))
                paired_ranges[name] = (float(paired.min()), float(paired.max()))
            if "mib" in methods:
                ratio = ratios["mib bf16 / fp32 eager, paired"]
                targets["mib bf16 eager >= 3x mib fp32 eager (paired median)"] = ratio >= 3.0
                if args.compile:
                    best = max(results["mib/bf16/compiled"], results["mib/bf16/eager"]) / results["mib/fp32/eager"]
                    ratios["mib best bf16 / fp32 eager"] = best
                    paired = np.divide(samples["mib/bf16/compiled"], samples["mib/fp32/eager"])
                    ratios["mib bf16 compiled / fp32 eager, paired"] = float(np.median(paired))
                    paired_ranges["mib compiled"] = (float(paired.min()), float(paired.max()))
        if args.compile:
            for name in methods:
                for precision in args.precision:
                    ratios[f"{name} {precision} compiled / eager"] = (
                        results[f"{name}/{precision}/compiled"] / results[f"{name}/{precision}/eager"]
                    )
            if "mib" in methods and "bf16" in args.precision:
                targets["mib bf16 compiled > bf16 eager"] = ratios["mib bf16 compiled / eager"] > 1.0
        for name, value in ratios.items():
            method = "mib compiled" if name.startswith("mib bf16 compiled / fp32") else name.split()[0]
            spread = paired_ranges[method] if name.endswith("paired") else None
            print(f"{name:42s} {value:.3f}x" + (f"  (rounds {spread[0]:.2f}-{spread[1]:.2f}x)" if spread else ""))
        for name, met in targets.items():
            print(f"target {name}: {'met' if met else 'MISSED'}")
        peak = gemm_peak(th.bfloat16, device)
        encoder = {}
        for precision in args.precision:
            seconds, flops = time_encoder(precision, PaperShapedEnv(), args.batch_size, device)
            encoder[precision] = {"seconds_forward_backward": seconds, "flops": flops, "flop_per_s": flops / seconds,
                                  "fraction_of_bf16_gemm_peak": flops / seconds / peak}  # fmt: skip
            print(f"image encoder {precision}: {seconds * 1e3:.1f} ms forward+backward at batch {args.batch_size}, "
                  f"{flops / seconds / 1e9:.0f} GFLOP/s = {flops / seconds / peak:.1%} of the bf16 GEMM peak "
                  f"({peak / 1e9:.0f} GFLOP/s, 2048^3)")  # fmt: skip
        compile_seconds = (
            {name: warmup_seconds[f"{name}/bf16/compiled"] - warmup_seconds[f"{name}/bf16/eager"] for name in methods}
            if args.compile and "bf16" in args.precision
            else {}
        )
        report.update(samples=samples, steps_per_second=results, ratios=ratios, targets_met=targets,
                      bf16_gemm_flop_per_s=peak, image_encoder=encoder, bf16_compile_seconds=compile_seconds,
                      paired_ratio_ranges=paired_ranges)  # fmt: skip
        suffix = "_compile" if args.compile else ""
        output = args.output or results_dir / f"update_throughput_precision{suffix}_{device.split(':')[0]}.json"
    elif args.fusion:
        variants = [f"{name}/fusion" for pair in FUSION_PAIRS.items() for name in pair]
        samples, results, _ = measure(variants, args, device)
        time_ratios, paired_ranges = {}, {}
        for mlp, transformer in FUSION_PAIRS.items():
            name = f"{transformer} / {mlp} time per step"
            time_ratios[name] = results[f"{mlp}/fusion"] / results[f"{transformer}/fusion"]
            paired = np.divide(samples[f"{mlp}/fusion"], samples[f"{transformer}/fusion"])
            time_ratios[name + ", paired"] = float(np.median(paired))
            paired_ranges[name] = (float(paired.min()), float(paired.max()))
            print(f"{name:52s} {time_ratios[name]:.3f}x  paired {time_ratios[name + ', paired']:.3f}x "
                  f"(rounds {paired.min():.2f}-{paired.max():.2f}x)")  # fmt: skip
        measured = time_ratios["mib_transformer / mib time per step, paired"]
        targets = {"mib_transformer / mib time per step <= 1.3 (paired median)": measured <= 1.3}
        for name, met in targets.items():
            print(f"target {name}: measured {measured:.3f}: {'met' if met else 'MISSED'}")
        precision = hardware.resolve_precision("auto", device)[0]
        report.update(samples=samples, steps_per_second=results, time_ratios=time_ratios, paired_ratio_ranges=paired_ranges,
                      targets_met=targets, precision=precision)  # fmt: skip
        output = args.output or results_dir / f"update_throughput_fusion_{device.split(':')[0]}.json"
    elif args.actor_pass:
        variants = [f"{name}/{order}" for name in ACTOR_PASS_METHODS for order in ("sac_ae_order", "previous_order")]
        samples, results, _ = measure(variants, args, device)
        costs = {name: results[f"{name}/previous_order"] / results[f"{name}/sac_ae_order"] for name in ACTOR_PASS_METHODS}
        for name, cost in costs.items():
            print(f"time per step, SAC-AE's order / previous order, {name:12s} {cost:.3f}x")
        report.update(samples=samples, steps_per_second=results, time_ratio_sac_ae_over_previous=costs)
        output = args.output or results_dir / f"update_throughput_actor_pass_{device.split(':')[0]}.json"
    elif args.compile:
        methods = [name for name in args.methods.split(",") if name]
        variants = [f"{name}/{mode}" for name in methods for mode in ("eager", "compiled")]
        samples, results, warmup_seconds = measure(variants, args, device)
        speedups = {name: results[f"{name}/compiled"] / results[f"{name}/eager"] for name in methods}
        compile_seconds = {name: warmup_seconds[f"{name}/compiled"] - warmup_seconds[f"{name}/eager"] for name in methods}
        for name in methods:
            print(f"compiled / eager {name:14s} {speedups[name]:.3f}x   compile time {compile_seconds[name]:.0f} s")
        target = 10.0 if device.startswith("cuda") else 1.1
        if "mib" in speedups:
            met = speedups["mib"] >= target
            print(f"target compiled / eager >= {target} for mib: measured {speedups['mib']:.3f}: {'met' if met else 'MISSED'}")
            report["targets_met"] = {f"mib compiled / eager >= {target}": met}
        report.update(samples=samples, steps_per_second=results, speedups=speedups, compile_seconds=compile_seconds)
        output = args.output or results_dir / f"update_throughput_compile_{device.split(':')[0]}.json"
    else:
        variants = ["a_mib", "b_mib_no_loss", "c_sb3_default", "d_sb3_mib_extractor"]
        samples, results, _ = measure(variants, args, device)
        ratios = {
            "a_over_b_time": results["b_mib_no_loss"] / results["a_mib"],
            "a_speedup_over_d": results["a_mib"] / results["d_sb3_mib_extractor"],
            "a_speedup_over_c": results["a_mib"] / results["c_sb3_default"],
        }
        targets = {
            "a_over_b_time <= 1.3": ratios["a_over_b_time"] <= 1.3,
            "a_speedup_over_d >= 1.25": ratios["a_speedup_over_d"] >= 1.25,
        }
        measured = {"a_over_b_time <= 1.3": ratios["a_over_b_time"], "a_speedup_over_d >= 1.25": ratios["a_speedup_over_d"]}
        for name, met in targets.items():
            print(f"target {name:26s} measured {measured[name]:.3f}: {'met' if met else 'MISSED'}")
        print(f"speed (a)/(c) = {ratios['a_speedup_over_c']:.3f}")
        report.update(samples=samples, steps_per_second=results, ratios=ratios, targets_met=targets)
        output = args.output or results_dir / "update_throughput.json"
    output.parent.mkdir(parents=True, exist_ok=True)
    output.write_text(json.dumps(report, indent=2))
    print(f"wrote {output}")


if __name__ == "__main__":
    main()
