"""Mixed precision: bf16 matmuls where the hardware runs them fast, fp32 for everything else.

``precision="bf16"`` means the large matrix products of a model (its hidden layers) run in bfloat16 with fp32
accumulation; weights, optimizer state, output layers, losses and reductions stay fp32. ``"auto"`` picks bf16 on
a device with fast bf16 matmuls (a CPU with AMX or AVX-512 BF16 under oneDNN, a CUDA GPU that supports bf16) and
fp32 elsewhere. ``"fp32"`` is plain float32, bit-identical to code that never heard of this module.
See docs/precision.md for the parity study behind the defaults.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable

import torch

from sb3_pref.gemm import ENV_VAR, requested_gemm
from sb3_pref.utils import cpuinfo_field

PRECISIONS = ("fp32", "bf16", "auto")
#: the default of every model's ``precision`` parameter (chosen from the parity study in docs/precision.md)
DEFAULT_PRECISION = "auto"
# /proc/cpuinfo flags of CPUs whose bf16 matmuls beat fp32 (Intel AMX; AVX-512 BF16 on Intel and AMD)
_FAST_BF16_CPU_FLAGS = ("amx_bf16", "avx512_bf16")


def _cpu_flags() -> frozenset[str]:
    return frozenset(cpuinfo_field("flags").split())


def cpu_vendor() -> str:
    """The CPU's vendor (``GenuineIntel``, ``AuthenticAMD``; "" off x86 Linux). MKL honours a pinned branch
    (``MKL_CBWR=AVX2``) on Intel CPUs only and takes its AUTO branch on others, so fp32 bytes differ by vendor."""
    return cpuinfo_field("vendor_id")


def fast_bf16(device: str | torch.device = "cpu") -> bool:
    """Whether ``device`` runs bf16 matmuls faster than fp32 (the rule behind ``precision="auto"``)."""
    device = torch.device(device)
    if device.type == "cuda":
        return torch.cuda.is_available() and torch.cuda.is_bf16_supported(including_emulation=False)
    if device.type != "cpu":
        return False
    if not torch.backends.mkldnn.is_available():
        return False
    return any(flag in _cpu_flags() for flag in _FAST_BF16_CPU_FLAGS)


def check_precision(precision: str, owner: str = "precision") -> None:
    if precision not in PRECISIONS:
        raise ValueError(f"{owner} must be one of {', '.join(PRECISIONS)}, got {precision!r}")


def resolve_precision(precision: str, device: str | torch.device = "cpu") -> str:
    """``"fp32"`` or ``"bf16"``: ``precision`` itself, or for ``"auto"`` bf16 exactly when ``fast_bf16(device)``."""
    check_precision(precision)
    if precision == "auto":
        return "bf16" if fast_bf16(device) else "fp32"
    return precision


def autocast(precision: str, device: str | torch.device) -> contextlib.AbstractContextManager:
    """``torch.autocast`` to bf16 for a resolved ``"bf16"``, a no-op for ``"fp32"``."""
    if precision == "fp32":
        return contextlib.nullcontext()
    return torch.autocast(torch.device(device).type, dtype=torch.bfloat16)


def in_fp32(fn: Callable[[torch.Tensor], torch.Tensor], x: torch.Tensor) -> torch.Tensor:
    """``fn(x)``; inside an autocast region, with autocast off and ``x`` cast to fp32 (an output layer of a bf16
    network). Outside one, exactly ``fn(x)``."""
    if not torch.is_autocast_enabled(x.device.type):
        return fn(x)
    with torch.autocast(x.device.type, enabled=False):
        return fn(x.float())


# Environment variables that pin the CPU code paths of fp32 arithmetic, so that a seed gives the same bytes on
# every x86 CPU with AVX2 of one vendor: MKL honours MKL_CBWR=AVX2 on Intel CPUs only (on an AMD EPYC it takes its
# AUTO branch, with fixed cache sizes), so an AMX Xeon and an EPYC give different bytes even pinned. Each must be
# set before the library it names loads; benchmarks/checks/pins.sh exports them. MKL_CBWR=AVX2 changes the bytes of a SAC
# collection on the AVX2-only EPYC itself (MKL's default path for AMD is not its AVX2 branch); the others do not.
ARITHMETIC_PINS = {
    "MKL_CBWR": "AVX2",  # MKL: conditional numerical reproducibility, its AVX2 branch on an Intel CPU
    "ATEN_CPU_CAPABILITY": "avx2",  # torch's vectorised elementwise and reduction kernels
    "ONEDNN_MAX_CPU_ISA": "AVX2",  # oneDNN's kernels
    "NPY_DISABLE_CPU_FEATURES": "X86_V4 AVX512_ICL AVX512_SPR",  # numpy's ufuncs dispatched for AVX-512
}


def arithmetic() -> dict[str, str]:
    """The CPU code paths this process's fp32 arithmetic takes: the CPU vendor, torch's kernel capability and the
    pins of ``ARITHMETIC_PINS`` that are set (a dataset card records it). The same pins give the same bytes on CPUs
    of one vendor; between Intel and AMD, MKL's branches differ (docs/analysis/cross-cpu-bytes.md). A GEMM route
    other than ``mkl`` set through ``SB3_PREF_GEMM`` (sb3_pref/gemm.py: the fused SAC and IQL updates read it) is
    recorded too; unset or ``mkl``, the record is what it was before routes existed."""
    pins = {k: os.environ[k] for k in ARITHMETIC_PINS if os.environ.get(k)}
    gemm = requested_gemm()
    if gemm != "mkl":
        pins[ENV_VAR] = gemm
    return {"cpu_vendor": cpu_vendor(), "cpu_capability": str(torch.backends.cpu.get_cpu_capability()), **pins}
