"""Which library runs the fp32 matrix products of the hand-written updates (IQL's fused update, the fused reward update).

Routes:

- ``"mkl"``: torch's own kernels (``torch.bmm``: MKL on a CPU, cuBLAS on a GPU). The code path that existed before
  routes did, bit for bit.
- ``"mkl_mm"``: torch's own kernels, one ``torch.mm`` per member instead of one ``torch.bmm``. On two threads MKL's
  ``bmm`` of 3 or 4 members is 10-30 % slower than the members one by one (each product then takes both threads);
  the same kernels, so within rounding of ``"mkl"``.
- ``"openblas"``: ``numpy.matmul`` (numpy's OpenBLAS) on zero-copy numpy views of the same tensors, writing into
  the same output buffers. MKL is known to take slow paths on some AMD CPUs; OpenBLAS does not.
- ``"onednn"``: oneDNN's inner-product primitive (``torch.ops.mkldnn._linear_pointwise``), one call per member.
- ``"auto"``: the fastest of these on this machine and thread count, timed once on the updates' shapes and cached
  per machine (``gemm_cache_path()``), so that every later run on the machine takes the same route (same seed,
  same bytes).

The route is chosen by the ``gemm`` argument of the updates, or when that is ``None`` by the environment variable
``SB3_PREF_GEMM`` (default ``"mkl"``: the measured gain of the others on the AVX2-only EPYC was within noise, and
``"auto"`` would make a seed's IQL bytes depend on which route a machine timed fastest). Only fp32 CPU tensors take a route other than ``"mkl"``: on a GPU and in
bf16, every route resolves to ``"mkl"``. docs/precision.md#gemm-routes has the measurements.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import platform
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

ROUTES = ("mkl", "mkl_mm", "openblas", "onednn")
GEMM_CHOICES = (*ROUTES, "auto")
ENV_VAR = "SB3_PREF_GEMM"
ENV_CACHE = "SB3_PREF_GEMM_CACHE"
DEFAULT_GEMM = "mkl"


def check_gemm(gemm: str, owner: str = "gemm") -> None:
    if gemm not in GEMM_CHOICES:
        raise ValueError(f"{owner} must be one of {', '.join(GEMM_CHOICES)}, got {gemm!r}")


def requested_gemm(gemm: str | None = None) -> str:
    """``gemm`` itself, or for ``None`` the value of ``SB3_PREF_GEMM`` (``DEFAULT_GEMM`` if unset), checked."""
    if gemm is not None:
        check_gemm(gemm)
        return gemm
    value = os.environ.get(ENV_VAR, DEFAULT_GEMM).strip().lower() or DEFAULT_GEMM
    check_gemm(value, f"environment variable {ENV_VAR}")
    return value


def resolve_gemm(gemm: str | None = None, device: str | torch.device = "cpu", dtype: torch.dtype = torch.float32) -> str:
    """The route (one of ``ROUTES``) that ``gemm`` (or ``SB3_PREF_GEMM``) means for matmuls of ``dtype`` on ``device``."""
    gemm = requested_gemm(gemm)
    if torch.device(device).type != "cpu" or dtype != torch.float32:
        return "mkl"
    if gemm == "onednn" and not torch.backends.mkldnn.is_available():
        raise ValueError("gemm='onednn' needs a torch built with oneDNN (torch.backends.mkldnn.is_available() is False)")
    if gemm == "auto":
        return auto_route(torch.get_num_threads())
    return gemm


# ---------------------------------------------------------------------- bound products
@functools.cache
def _openblas_threads(n: int) -> None:
    """numpy's OpenBLAS on as many threads as torch (it starts with one per core, whatever torch was told)."""
    from threadpoolctl import threadpool_limits

    threadpool_limits(limits=n, user_api="blas")


def bind_bmm(route: str, a: torch.Tensor, b: torch.Tensor, out: torch.Tensor) -> Callable[[], None]:
    """A no-argument callable that writes the batched product ``a @ b`` ((n, m, k) @ (n, k, p)) into ``out``.

    The operands are fixed buffers (views are taken once here); ``out`` must be contiguous for ``"openblas"``."""
    if route == "mkl":
        return functools.partial(torch.bmm, a, b, out=out)
    if route == "mkl_mm":
        triples = [(a[i], b[i], out[i]) for i in range(a.shape[0])]

        def run_mm() -> None:
            for x, y, o in triples:
                torch.mm(x, y, out=o)

        return run_mm
    if route == "openblas":
        _openblas_threads(torch.get_num_threads())
        if not out.is_contiguous():
            raise ValueError("the openblas route writes into contiguous outputs only")
        return functools.partial(np.matmul, a.numpy(), b.numpy(), out=out.numpy())
    if route == "onednn":
        bt = b.transpose(-2, -1)  # _linear_pointwise takes the weight as (out, in)
        pairs = [(a[i], bt[i], out[i]) for i in range(a.shape[0])]
        linear = torch.ops.mkldnn._linear_pointwise

        def run() -> None:
            for x, w, o in pairs:
                o.copy_(linear(x, w, None, "none", [], ""))

        return run
    raise ValueError(f"gemm route must be one of {', '.join(ROUTES)}, got {route!r}")


# ---------------------------------------------------------------------- auto: time the routes once per machine
# Shapes of the two updates at their defaults: IQL (4 members, batch 256, 256 hidden, 43 inputs + bias) and the
# 3-member MR ensemble (32 pairs x 2 x 25 steps = 1,600 rows, 256 hidden); forward, weight-gradient (transposed
# left operand) and input-gradient (transposed right operand) products.
_PROBE_SHAPES = (
    (4, 256, 257, 256, False, False),
    (4, 257, 256, 256, True, False),
    (4, 256, 256, 44, False, True),
    (3, 1600, 256, 256, False, False),
    (3, 256, 1600, 256, True, False),
    (3, 1600, 256, 256, False, True),
)


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as fh:
            return next((ln.split(":", 1)[1].strip() for ln in fh if ln.startswith("model name")), "")
    except OSError:
        return ""


def _machine_key() -> str:
    model, flags = "", ""
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name") and not model:
                    model = line.split(":", 1)[1].strip()
                if line.startswith("flags") and not flags:
                    flags = line.split(":", 1)[1].strip()
    except OSError:
        pass
    parts = [platform.node(), platform.machine(), model, flags, torch.__version__, np.__version__,
             str(torch.get_num_threads())]  # fmt: skip
    return hashlib.sha256("|".join(parts).encode()).hexdigest()[:16]


def gemm_cache_path() -> Path:
    """Where ``"auto"`` keeps its choice per machine: ``SB3_PREF_GEMM_CACHE`` or ``~/.cache/sb3_pref/gemm_routes.json``."""
    env = os.environ.get(ENV_CACHE)
    return Path(env) if env else Path.home() / ".cache" / "sb3_pref" / "gemm_routes.json"


def time_routes(repeats: int = 3, routes: tuple[str, ...] = ROUTES) -> dict[str, float]:
    """Seconds per pass over the probe shapes for each route (best of ``repeats``, routes interleaved)."""
    gen = torch.Generator().manual_seed(0)
    cases = []
    for n, m, k, p, trans_a, trans_b in _PROBE_SHAPES:
        a = torch.randn(n, k, m, generator=gen).transpose(1, 2) if trans_a else torch.randn(n, m, k, generator=gen)
        b = torch.randn(n, p, k, generator=gen).transpose(1, 2) if trans_b else torch.randn(n, k, p, generator=gen)
        cases.append((a, b, torch.empty(n, m, p)))
    if not torch.backends.mkldnn.is_available():
        routes = tuple(r for r in routes if r != "onednn")
    bound = {r: [bind_bmm(r, a, b, o) for a, b, o in cases] for r in routes}
    best = {r: float("inf") for r in routes}
    for _ in range(repeats + 1):  # the first pass warms up
        for r in routes:
            t0 = time.perf_counter()
            for fn in bound[r]:
                fn()
            best[r] = min(best[r], time.perf_counter() - t0)
    return best


@functools.cache
def auto_route(threads: int) -> str:
    """The fastest route on this machine at ``threads`` torch threads (the current count): read from
    ``gemm_cache_path()``, else timed and stored."""
    path, key = gemm_cache_path(), _machine_key()
    try:
        cached = json.loads(path.read_text())
        entry = cached.get(key)
        if isinstance(entry, dict) and entry.get("route") in ROUTES:
            return entry["route"]
    except (OSError, ValueError, AttributeError):
        cached = {}
    times = time_routes()
    route = min(times, key=times.get)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        cached = cached if isinstance(cached, dict) else {}
        # the timings and the load they were taken under, for whoever wonders why (delete the entry to time again)
        cached[key] = {"route": route, "seconds": {k: round(v, 6) for k, v in times.items()}, "cpu": _cpu_model(),
                       "threads": torch.get_num_threads(), "load_avg_1min": round(os.getloadavg()[0], 2)}  # fmt: skip
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".gemm_routes.")
        with os.fdopen(fd, "w") as fh:
            json.dump(cached, fh, indent=1)
        os.replace(tmp, path)
    except OSError:
        pass  # a read-only home still gets the timed choice, only not cached
    return route
