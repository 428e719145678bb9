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
- ``"per_product"``: each product on the route that is fastest at its own shapes and strides, timed the first
  time a product of that layout is bound on this machine and thread count, and cached like ``"auto"``. Where the
  best route differs by shape (on the AVX-512 BF16 EPYC: oneDNN for the large products, MKL for the skinny
  ones), this beats any single route.
- ``"auto"``: the fastest single route of the first four on this machine and thread count, timed once on the
  updates' shapes and cached per machine (``gemm_cache_path()``), so that every later run on the machine takes the
  same route (same seed, same bytes).

The route is chosen by the ``gemm`` argument of the updates, or when that is ``None`` by the environment variable
``SB3_PREF_GEMM`` (default ``"mkl"``: the measured gain of the others on the AVX2-only EPYC was within noise, and
``"auto"`` or ``"per_product"`` would make a seed's IQL bytes depend on what a machine timed fastest). Only fp32
CPU tensors take a route other than ``"mkl"``: on a GPU and in bf16, every route resolves to ``"mkl"``.
docs/precision.md#gemm-routes has the measurements.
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

from sb3_pref.utils import cpuinfo_field

ROUTES = ("mkl", "mkl_mm", "openblas", "onednn")
PER_PRODUCT = "per_product"
GEMM_CHOICES = (*ROUTES, PER_PRODUCT, "auto")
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
    if route == PER_PRODUCT:
        route = product_route(a, b, out)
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
    raise ValueError(f"gemm route must be one of {', '.join((*ROUTES, PER_PRODUCT))}, got {route!r}")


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
    return cpuinfo_field("model name")


def _machine_key() -> str:
    model, flags = cpuinfo_field("model name"), cpuinfo_field("flags")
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
    bound = {r: _in_turn([bind_bmm(r, a, b, o) for a, b, o in cases]) for r in routes}
    return _best_seconds(bound, repeats + 1)  # the first pass warms up


def _in_turn(fns: list[Callable[[], None]]) -> Callable[[], None]:
    def run() -> None:
        for fn in fns:
            fn()

    return run


def _best_seconds(bound: dict[str, Callable[[], None]], rounds: int, calls: dict[str, int] | None = None) -> dict[str, float]:
    """Seconds per call of each route's callable: the best of ``rounds`` rounds of ``calls[route]`` calls (one
    without ``calls``), the routes interleaved within each round."""
    best = {r: float("inf") for r in bound}
    for _ in range(rounds):
        for r, fn in bound.items():
            n = calls[r] if calls else 1
            t0 = time.perf_counter()
            for _ in range(n):
                fn()
            best[r] = min(best[r], (time.perf_counter() - t0) / n)
    return best


def _read_cache(path: Path) -> dict:
    try:
        cached = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    return cached if isinstance(cached, dict) else {}


def _write_cache(path: Path, key: str, entry: dict) -> None:
    """Set ``key`` of the cache file to ``entry`` (the file re-read first, replaced atomically)."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        cached = _read_cache(path)
        cached[key] = entry
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".gemm_routes.")
        with os.fdopen(fd, "w") as fh:
            json.dump(cached, fh, indent=1)
        os.replace(tmp, path)
    except OSError:
        pass  # a read-only home still gets the timed choice, only not cached


@functools.cache
def auto_route(threads: int) -> str:
    """The fastest route on this machine at ``threads`` torch threads (the current count): read from
    ``gemm_cache_path()``, else timed and stored."""
    path, key = gemm_cache_path(), _machine_key()
    entry = _read_cache(path).get(key)
    if isinstance(entry, dict) and entry.get("route") in ROUTES:
        return entry["route"]
    times = time_routes()
    route = min(times, key=times.get)
    # the timings and the load they were taken under, for whoever wonders why (delete the entry to time again)
    _write_cache(path, key, {"route": route, "seconds": {k: round(v, 6) for k, v in times.items()}, "cpu": _cpu_model(),
                             "threads": torch.get_num_threads(), "load_avg_1min": round(os.getloadavg()[0], 2)})  # fmt: skip
    return route


# ---------------------------------------------------------------------- per_product: the fastest route for each layout
def product_layout(a: torch.Tensor, b: torch.Tensor, out: torch.Tensor) -> str:
    """A product's operand shapes and strides, the key its route is cached under."""
    return " ".join(f"{'x'.join(map(str, t.shape))}/{'.'.join(map(str, t.stride()))}" for t in (a, b, out))


def _product_routes(out: torch.Tensor) -> list[str]:
    """The routes ``"per_product"`` may take for a product written into ``out``. On more than one thread OpenBLAS
    is left out: alone its products are fast, but its threads spin after each one and take the cores from torch's
    (the whole IQL step on the ``openblas`` route is 12x slower on 2 threads, docs/precision.md)."""
    one_thread = torch.get_num_threads() == 1
    return [r for r in ROUTES if (r != "openblas" or (one_thread and out.is_contiguous()))
            and (r != "onednn" or torch.backends.mkldnn.is_available())]  # fmt: skip


def time_product(
    a: torch.Tensor, b: torch.Tensor, out: torch.Tensor, repeats: int = 5, budget_s: float = 0.004
) -> dict[str, float]:
    """Seconds per call of each route ``"per_product"`` may take for ``a @ b -> out`` (``_product_routes``), on
    fresh operands of the same shapes and strides (``out`` and the operands themselves are not written): the best
    of ``repeats`` rounds of about ``budget_s`` each, after a warm-up, routes interleaved."""
    gen = torch.Generator().manual_seed(0)
    copies = [torch.empty_strided(t.shape, t.stride()).normal_(generator=gen) for t in (a, b)]
    target = torch.empty_strided(out.shape, out.stride())
    bound = {r: bind_bmm(r, *copies, target) for r in _product_routes(target)}
    calls = {}
    for r, fn in bound.items():  # warm-up, and the calls that fill a round's budget
        t0 = time.perf_counter()
        fn()
        calls[r] = max(1, min(200, int(budget_s / max(time.perf_counter() - t0, 1e-6))))
    return _best_seconds(bound, repeats, calls)


def product_route(a: torch.Tensor, b: torch.Tensor, out: torch.Tensor) -> str:
    """The route ``"per_product"`` takes for this product: cached per machine, thread count and layout in
    ``gemm_cache_path()``, else timed (``time_product``, a fraction of a second) and stored."""
    if a.device.type != "cpu" or a.dtype != torch.float32:
        return "mkl"
    path, key, layout = gemm_cache_path(), f"{_machine_key()} {PER_PRODUCT}", product_layout(a, b, out)
    entry = _read_cache(path).get(key)
    if not isinstance(entry, dict) or not isinstance(entry.get("routes"), dict):  # none yet, or not ours: time anew
        entry = {"cpu": _cpu_model(), "threads": torch.get_num_threads(), "routes": {}}
    routes = entry["routes"]
    route = routes.get(layout)
    if route in _product_routes(out):
        return route
    times = time_product(a, b, out)
    route = min(times, key=times.get)
    routes[layout] = route
    _write_cache(path, key, entry)
    return route
