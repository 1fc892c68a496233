"""What this machine can do: the one module of sb3-mib that inspects the hardware.

Every hardware-specific choice asks it: what ``precision="auto"`` resolves to, whether oneDNN's fused conv+ReLU
kernel exists, the convolutions' memory format, TF32, CUDA graphs and inductor's options, and thread counts.
Nothing else reads CPU flags or CUDA properties, so that tests can patch :func:`cpu` and :func:`cuda` and run an
AVX2 machine's branches on an AMX machine, and the other way round.

"Native bf16" means a device whose bf16 matmuls and convolutions run at least as fast as fp32:

- a CPU with AMX-BF16 or AVX512-BF16 (Sapphire Rapids and later, Zen 4 and later) whose oneDNN may use them;
- a CUDA device of compute capability 8.0 or more (A100, H100, RTX 30xx and later).

Elsewhere bf16 is emulated: on an AVX-512 CPU without AVX512-BF16 (Skylake to Ice Lake) oneDNN converts every
operand in software, and on an AVX2-only CPU (Zen 2/3, most laptops) oneDNN has no bf16 kernel at all and aten's
reference ones run. ``ONEDNN_MAX_CPU_ISA`` caps what oneDNN uses (``AVX2`` makes an AMX machine run AVX2 kernels,
and torch's own bf16 checks then say no): this probe honours the cap, so the whole package behaves as on that CPU.
"""

from __future__ import annotations

import functools
import os
import platform
import warnings
from dataclasses import asdict, dataclass
from typing import Any

import torch as th

__all__ = [
    "CPUCapability",
    "CUDACapability",
    "compile_options",
    "cpu",
    "cuda",
    "cuda_graphs",
    "default_device",
    "describe",
    "fused_conv_relu",
    "image_memory_format",
    "native_bf16",
    "report",
    "resolve_precision",
    "set_tf32",
    "tf32_enabled",
    "torch_threads",
]

# oneDNN's ONEDNN_MAX_CPU_ISA values below which it has no native bf16 instructions (its docs' ISA order).
_ISAS_WITHOUT_NATIVE_BF16 = frozenset({"SSE41", "AVX", "AVX2", "AVX2_VNNI", "AVX2_VNNI_2", "AVX512_CORE", "AVX512_CORE_VNNI"})
_ISAS_WITHOUT_AVX512 = frozenset({"SSE41", "AVX", "AVX2", "AVX2_VNNI", "AVX2_VNNI_2"})


@dataclass(frozen=True)
class CPUCapability:
    """The CPU as torch and oneDNN see it.

    :param name: the CPU's model name
    :param isa: aten's vector kernels, ``torch.backends.cpu.get_cpu_capability()`` (``"AVX2"``, ``"AVX512"``, ...)
    :param avx2: the CPU has AVX2 (and FMA)
    :param avx512: the CPU has AVX-512 (F, BW, VL, DQ), and oneDNN may use it
    :param avx512_bf16: the CPU has AVX512-BF16, and oneDNN may use it
    :param amx_bf16: the CPU has AMX-BF16 tiles, and oneDNN may use them
    :param onednn_max_isa: ``ONEDNN_MAX_CPU_ISA`` when set (a cap on oneDNN's kernels), else None
    :param onednn_bf16: oneDNN has bf16 kernels here, native or emulated (torch's ``_is_mkldnn_bf16_supported``)
    :param physical_cores: cores (not hyper-threads)
    """

    name: str
    isa: str
    avx2: bool
    avx512: bool
    avx512_bf16: bool
    amx_bf16: bool
    onednn_max_isa: str | None
    onednn_bf16: bool
    physical_cores: int

    @property
    def native_bf16(self) -> bool:
        """Whether oneDNN runs bf16 natively here (AMX-BF16 or AVX512-BF16), not emulated."""
        return self.onednn_bf16 and (self.amx_bf16 or self.avx512_bf16)

    @property
    def summary(self) -> str:
        """``"AMX-BF16"``, ``"AVX512-BF16"``, ``"AVX-512 without bf16"``, ``"AVX2"``, ...: what decides bf16's speed."""
        if self.amx_bf16:
            return "AMX-BF16"
        if self.avx512_bf16:
            return "AVX512-BF16"
        if self.avx512:
            return "AVX-512 without bf16"
        return "AVX2" if self.avx2 else self.isa


@dataclass(frozen=True)
class CUDACapability:
    """A CUDA device: its name, compute capability, and whether it runs bf16 and TF32 natively (capability >= 8.0)."""

    name: str
    capability: tuple[int, int]

    @property
    def native_bf16(self) -> bool:
        return self.capability >= (8, 0)


def _cpu_flags() -> dict[str, Any]:
    """CPU flags from torch's cpuinfo (``torch.cpu.get_capabilities``, torch >= 2.10), else its older predicates."""
    get_capabilities = getattr(th.cpu, "get_capabilities", None)
    if get_capabilities is not None:
        return dict(get_capabilities())
    probe = {"avx2": "_is_avx2_supported", "avx512_bw": "_is_avx512_supported", "avx512_bf16": "_is_avx512_bf16_supported"}
    flags: dict[str, Any] = {name: bool(getattr(th.cpu, function, lambda: False)()) for name, function in probe.items()}
    flags["avx512_f"] = flags["avx512_vl"] = flags["avx512_dq"] = flags["avx512_bw"]
    flags["amx_bf16"] = bool(getattr(th.cpu, "_is_amx_tile_supported", lambda: False)())
    return flags


def _cpu_name() -> str:
    try:
        with open("/proc/cpuinfo") as cpuinfo:
            for line in cpuinfo:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def cpu_model_id(path: str = "/proc/cpuinfo") -> str:
    """The CPU's vendor, family and model as Linux reports them (``AuthenticAMD family 25 model 1``: a Zen 3 EPYC,
    which names itself only "AMD EPYC" in a VM), or "" where ``/proc/cpuinfo`` is not there. Results files record
    it beside :func:`describe`, so that two CPUs of one name stay apart.

    :param path: the file to read
    """
    fields: dict[str, str] = {}
    try:
        with open(path) as cpuinfo:
            for line in cpuinfo:
                key, _, value = line.partition(":")
                if key.strip() in ("vendor_id", "cpu family", "model") and key.strip() not in fields:
                    fields[key.strip()] = value.strip()
                if not line.strip():
                    break  # the first processor says it all
    except OSError:
        return ""
    if "cpu family" not in fields:
        return ""
    return f"{fields.get('vendor_id', '')} family {fields['cpu family']} model {fields.get('model', '?')}".strip()


def _onednn_bf16() -> bool:
    if not th.backends.mkldnn.is_available():
        return False
    try:
        return bool(th.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        return False


@functools.cache
def cpu() -> CPUCapability:
    """This CPU's capabilities (read once per process)."""
    flags = _cpu_flags()
    cap = os.environ.get("ONEDNN_MAX_CPU_ISA", os.environ.get("DNNL_MAX_CPU_ISA", "")).strip().upper() or None
    avx512 = all(flags.get(name, False) for name in ("avx512_f", "avx512_bw", "avx512_vl", "avx512_dq"))
    native_allowed = cap is None or cap not in _ISAS_WITHOUT_NATIVE_BF16
    return CPUCapability(
        name=_cpu_name(),
        isa=th.backends.cpu.get_cpu_capability(),
        avx2=bool(flags.get("avx2", False)),
        avx512=avx512 and (cap is None or cap not in _ISAS_WITHOUT_AVX512),
        avx512_bf16=bool(flags.get("avx512_bf16", False)) and native_allowed,
        # AMX needs a cap at or above AVX512_CORE_AMX; only the caps named above are known to exclude it
        amx_bf16=bool(flags.get("amx_bf16", False))
        and native_allowed
        and (cap is None or "AMX" in cap or cap in ("ALL", "DEFAULT")),
        onednn_max_isa=cap,
        onednn_bf16=_onednn_bf16(),
        physical_cores=int(flags.get("num_physical_cores", 0)) or (os.cpu_count() or 1),
    )


@functools.cache
def cuda(index: int = 0) -> CUDACapability | None:
    """CUDA device ``index``'s capabilities, or None without CUDA."""
    if not th.cuda.is_available():
        return None
    return CUDACapability(th.cuda.get_device_name(index), tuple(th.cuda.get_device_capability(index)))  # type: ignore[arg-type]


def default_device() -> str:
    """``"cuda"`` where a CUDA device is available, else ``"cpu"`` (SB3's ``device="auto"``)."""
    return "cuda" if cuda() is not None else "cpu"


def _device(device: th.device | str) -> th.device:
    if isinstance(device, th.device):  # the hot path: the encoder and the train loop ask with a tensor's device
        return device
    return th.device(default_device() if device == "auto" else device)


def native_bf16(device: th.device | str) -> bool:
    """Whether ``device`` runs bf16 matmuls and convolutions natively (faster than fp32), not emulated."""
    device = _device(device)
    if device.type == "cuda":
        capability = cuda(device.index or 0)
        return capability is not None and capability.native_bf16
    if device.type == "cpu":
        return cpu().native_bf16
    return False


def describe(device: th.device | str) -> str:
    """``device`` in a few words: the CPU's model and what decides bf16's speed, or the CUDA device's name."""
    device = _device(device)
    if device.type == "cuda":
        capability = cuda(device.index or 0)
        if capability is None:
            return "CUDA (unavailable)"
        return f"{capability.name} (compute capability {capability.capability[0]}.{capability.capability[1]})"
    info = cpu()
    capped = f", ONEDNN_MAX_CPU_ISA={info.onednn_max_isa}" if info.onednn_max_isa else ""
    return f"{info.name} ({info.summary}{capped})"


_warned_emulated: set[str] = set()


def resolve_precision(precision: str, device: th.device | str) -> tuple[str, str]:
    """The precision a model computes in on ``device``, and why, for a requested ``"auto"``, ``"fp32"`` or ``"bf16"``.

    ``"auto"`` is ``"bf16"`` where ``device`` runs bf16 natively, else ``"fp32"``. An explicit ``"bf16"`` on a device
    that only emulates it stays ``"bf16"`` and warns, once per process and device kind, with the command that measures
    the slowdown on this machine (no factor is quoted: none measured on an emulating CPU is committed).

    :return: ``(precision, reason)``: ``"fp32"`` or ``"bf16"``, and why, to log
    """
    device = _device(device)
    where = describe(device)
    native = native_bf16(device)
    if precision == "auto":
        resolved = "bf16" if native else "fp32"
        return resolved, f"precision='auto': {'native' if native else 'no native'} bf16 on {where}"
    if precision == "bf16" and not native and device.type not in _warned_emulated:
        _warned_emulated.add(device.type)
        warnings.warn(
            f"precision='bf16' on {where}: this device has no native bf16, so bf16 is emulated and runs slower than fp32 "
            "(`python -m sb3_mib.info --speed` measures both here). Pass precision='auto' (bf16 only where it is native) "
            "or precision='fp32'.",
            UserWarning,
            stacklevel=3,
        )
    return precision, f"precision={precision!r} asked for, on {where}"


def fused_conv_relu(device: th.device | str) -> bool:
    """Whether bf16 convolutions take oneDNN's fused conv+ReLU kernel: on a CPU with native bf16 only (where bf16 is
    emulated its fusion saves nothing measurable, and on AVX2 the kernel does not exist)."""
    return _device(device).type == "cpu" and cpu().native_bf16


def image_memory_format() -> th.memory_format:
    """The memory format of images and feature maps: channels-last everywhere. oneDNN picks channels-last
    convolution kernels on AVX2 and AVX-512 alike (``ONEDNN_VERBOSE=1``: ``brg_conv_fwd:avx2`` and
    ``brg_conv_fwd:avx512_core`` on ``acdb`` tensors; an earlier measurement gave 1.35x faster MIB updates than
    NCHW); cuDNN takes either."""
    return th.channels_last


def cuda_graphs(device: th.device | str) -> bool:
    """Whether a compiled step is replayed as a CUDA graph (``mode="reduce-overhead"``): on CUDA devices."""
    return _device(device).type == "cuda"


def compile_options(device: th.device | str) -> dict[str, Any]:
    """``torch.compile``'s defaults for a gradient step on ``device``: CUDA graphs on CUDA, plain inductor elsewhere."""
    return {"mode": "reduce-overhead" if cuda_graphs(device) else None, "dynamic": False}


def set_tf32(enabled: bool) -> None:
    """TF32 matmuls and convolutions on CUDA devices that have it (off by default in torch: fp32 stays fp32)."""
    th.backends.cuda.matmul.allow_tf32 = enabled
    th.backends.cudnn.allow_tf32 = enabled


def tf32_enabled() -> dict[str, bool]:
    """Torch's TF32 switches, for reports."""
    return {"matmul": bool(th.backends.cuda.matmul.allow_tf32), "cudnn": bool(th.backends.cudnn.allow_tf32)}


def torch_threads() -> int:
    """Threads torch's CPU kernels use (``torch.get_num_threads()``; ``OMP_NUM_THREADS`` sets it)."""
    return th.get_num_threads()


def machine() -> str:
    """What a results file ran on: the CPU's cores, name and model and, when torch sees one, the GPU
    (``2 CPU cores (AMD EPYC (AVX2), AuthenticAMD family 25 model 1), no GPU``)."""
    gpu = f", GPU {describe('cuda')}" if cuda() is not None else ", no GPU"
    model_id = cpu_model_id()  # one read of /proc/cpuinfo
    model = f", {model_id}" if model_id else ""
    return f"{os.cpu_count()} CPU cores ({describe('cpu')}{model}){gpu}"


def report() -> dict[str, Any]:
    """The probe's findings as plain values, for :func:`sb3_mib.info.system_info`."""
    info = cpu()
    cuda_info = cuda()
    return {
        "cpu": {**asdict(info), "summary": info.summary, "native_bf16": info.native_bf16, "torch_threads": torch_threads()},
        "cuda": None if cuda_info is None else {**asdict(cuda_info), "native_bf16": cuda_info.native_bf16},
        "default_device": default_device(),
        "auto_precision": resolve_precision("auto", default_device())[0],
    }
