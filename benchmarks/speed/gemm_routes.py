"""fp32 GEMM routes (sb3_pref/gemm.py) against the compute floor: IQL's fused gradient step and the MR ensemble's step.

For each route (mkl, openblas, onednn) times, in interleaved blocks on the CPU:

- the IQL gradient step (batch 256, obs 39, act 4, 256 x 256; batch sampling and Adam included): the
  straightforward CORL-like update (``ReferenceIQL``) and ``sb3_pref.IQL``'s fused update on each route;
- the reward-model step (3 x MR-linear, 32 pairs of 25-step segments, 43 features, 256 x 256; gather, loss, backward,
  Adam): the readable autograd step of ``RewardEnsemble.fit`` and ``FusedRewardStep`` on each route. An epoch on
  10,500 pairs is ceil(10,500 / 32) = 329 such steps.

The floor of a step is its matmul FLOPs at the rate of a 1024^3 fp32 matmul (torch.mm or numpy.matmul, whichever is
faster), measured at the start of every block: "x floor" is the median over blocks of step time / that block's floor
(a shared machine's load moves both), "best x floor" the best step time over the best rate of the run. Prints the
CPU, the load average and the thread count; writes a CSV (the rows of other thread counts are kept).

Then where a fused step's time goes: the batched products one step runs (their shapes and strides recorded by
wrapping ``bind_bmm`` in an untimed instance), each timed alone on every route with its operands warm in cache,
summed per route and at the best route per product. "Shape floor" is the step's FLOPs at the rate that best sum
achieves: what the products at their own (small) shapes allow, before any elementwise work or cache misses.

    python benchmarks/speed/gemm_routes.py [--threads 1] [--repeats 5] [--iql-steps 200] [--reward-steps 20]
        [--out benchmarks/results/speed/gemm_routes.csv]
"""

from __future__ import annotations

import argparse
import csv
import itertools
import json
import math
import os
import platform
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from iql_throughput import iql_step_flops, make_data  # noqa: E402

from sb3_pref.gemm import ENV_CACHE, PER_PRODUCT, ROUTES  # noqa: E402

VARIANTS = (*ROUTES, PER_PRODUCT)  # the routes timed as whole steps

REWARD = {"members": 3, "batch": 32, "length": 25, "features": 43, "hidden": 256, "pairs_per_epoch": 10_500}


def cpu_name() -> str:
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def big_gemm_rate(n: int = 1024, seconds: float = 1.0) -> dict[str, float]:
    """Best FLOP/s of an n^3 fp32 matmul through torch.mm (MKL) and numpy.matmul (OpenBLAS), interleaved, over
    ``seconds`` (at least one round)."""
    from sb3_pref.gemm import _openblas_threads

    _openblas_threads(torch.get_num_threads())
    a, b, out = torch.randn(n, n), torch.randn(n, n), torch.empty(n, n)
    an, bn, on = a.numpy(), b.numpy(), out.numpy()
    runs = {"torch.mm": lambda: torch.mm(a, b, out=out), "numpy.matmul": lambda: np.matmul(an, bn, out=on)}
    best = dict.fromkeys(runs, 0.0)
    for fn in runs.values():
        fn()
    t_end = time.perf_counter() + seconds
    while time.perf_counter() < t_end or not all(best.values()):
        for name, fn in runs.items():
            t0 = time.perf_counter()
            for _ in range(3):
                fn()
            best[name] = max(best[name], 3 * 2 * n**3 / (time.perf_counter() - t0))
    return best


def reward_step_flops(members: int, batch: int, length: int, features: int, hidden: int, **_: int) -> int:
    """Matmul FLOPs of one step: forward, weight gradients of every layer, input gradients of all but the first."""
    rows = members * batch * 2 * length
    dims = [features, hidden, hidden, 1]
    fwd = sum(2 * rows * a * b for a, b in itertools.pairwise(dims))
    return 2 * fwd + sum(2 * rows * a * b for a, b in itertools.pairwise(dims[1:]))


# ---------------------------------------------------------------------- IQL
def iql_variants(steps: int) -> dict[str, Callable[[], None]]:
    from sb3_pref import IQL
    from sb3_pref.algos.iql.reference import ReferenceIQL

    data = make_data(20_000, 39, 4)
    ref = ReferenceIQL(39, 4)
    tensors = {k: torch.as_tensor(v) for k, v in data.items()}

    def run_ref() -> None:
        for _ in range(steps):
            ref.update(*ref.sample(tensors, 256))

    variants = {"straightforward (ReferenceIQL)": run_ref}
    for route in VARIANTS:
        os.environ["SB3_PREF_GEMM"] = route  # read when the fused update is built, in the first learn()
        model = IQL("MlpPolicy", None, dataset=data, batch_size=256, seed=0, device="cpu", precision="fp32")
        model.learn(20, log_interval=0)
        assert model._fused_update is not None and model._fused_update.gemm == route

        def run(model=model) -> None:
            model.learn(steps, log_interval=0, reset_num_timesteps=False)

        variants[f"fused, {route}"] = run
    os.environ.pop("SB3_PREF_GEMM")
    return variants


# ---------------------------------------------------------------------- reward models
def reward_variants(steps: int) -> dict[str, Callable[[], None]]:
    from sb3_pref.reward.fused import FusedRewardStep
    from sb3_pref.reward.networks import EnsembleMLP, preference_loss

    cfg = REWARD
    e, b, length = cfg["members"], cfg["batch"], cfg["length"]
    gen = torch.Generator().manual_seed(0)
    n_pairs = 2_000
    feats = torch.randn(n_pairs * 2 * length, cfg["features"], generator=gen)
    rows = torch.randperm(len(feats), generator=gen).view(n_pairs, 2, length)
    mu = (torch.rand(n_pairs, generator=gen) < 0.5).float()

    def batches():
        while True:
            perms = torch.argsort(torch.rand(e, n_pairs, generator=gen), dim=1)
            for lo in range(0, n_pairs - b + 1, b):
                yield perms[:, lo : lo + b]

    def readable() -> Callable[[], None]:
        net = EnsembleMLP(e, cfg["features"], (cfg["hidden"],) * 2, "linear", torch.Generator().manual_seed(1))
        opt = torch.optim.Adam(net.parameters(), lr=1e-3)
        it = batches()

        def run() -> None:
            for _ in range(steps):
                batch = next(it)
                x = feats[rows[batch].reshape(e, -1)]
                ret = net(x).reshape(e, b, 2, length).sum(-1)
                losses = preference_loss(ret[..., 0], ret[..., 1], mu[batch], "linear")
                opt.zero_grad(set_to_none=True)
                losses.mean(1).sum().backward()
                opt.step()
                losses.detach().sum(1)

        return run

    def fused(route: str) -> Callable[[], None]:
        net = EnsembleMLP(e, cfg["features"], (cfg["hidden"],) * 2, "linear", torch.Generator().manual_seed(1))
        step = FusedRewardStep(net, length, route)
        opt = torch.optim.Adam(net.parameters(), lr=1e-3, fused=True)
        it = batches()

        def run() -> None:
            for _ in range(steps):
                batch = next(it)
                losses, _ = step(feats, rows[batch], mu[batch])
                opt.step()
                losses.sum(1)

        return run

    return {"readable autograd step": readable(), **{f"fused, {r}": fused(r) for r in VARIANTS}}


# ---------------------------------------------------------------------- where a step's time goes
def _signature(a: torch.Tensor, b: torch.Tensor, out: torch.Tensor) -> tuple:
    return tuple((tuple(t.shape), tuple(t.stride())) for t in (a, b, out))


def _operands(sig: tuple) -> list[torch.Tensor]:
    gen = torch.Generator().manual_seed(0)
    return [torch.empty_strided(shape, stride).normal_(generator=gen) for shape, stride in sig]


def step_products(workload: str) -> tuple[dict[tuple, float], int]:
    """The batched products one step of the fused ``workload`` ("iql" or "reward") runs, as operand shapes and
    strides with their calls per step, recorded by wrapping ``bind_bmm`` in an instance built for this (never the
    timed one), and the products that stay in torch and bypass the routes (counted, not timed)."""
    import sb3_pref.algos.iql.fused as iql_fused
    import sb3_pref.reward.fused as reward_fused

    calls: dict[tuple, float] = {}
    original = iql_fused.bind_bmm

    def recording(route, a, b, out):
        fn, sig = original(route, a, b, out), _signature(a, b, out)
        calls.setdefault(sig, 0)
        if workload == "reward":  # the reward step's plan is bound once and runs each product once per step
            calls[sig] += 1
            return fn

        def counted() -> None:
            calls[sig] += 1
            fn()

        return counted

    iql_fused.bind_bmm = reward_fused.bind_bmm = recording
    try:
        if workload == "iql":
            from sb3_pref import IQL

            os.environ["SB3_PREF_GEMM"] = "openblas"  # a route that goes through bind_bmm for every product
            model = IQL("MlpPolicy", None, dataset=make_data(2_000, 39, 4), batch_size=256, seed=0, device="cpu",
                        precision="fp32")  # fmt: skip
            model.learn(10, log_interval=0)
            os.environ.pop("SB3_PREF_GEMM")
            calls = {k: v / 10 for k, v in calls.items()}
        else:
            reward_variants(1)["fused, openblas"]()
    finally:
        iql_fused.bind_bmm = reward_fused.bind_bmm = original
    return calls


def product_seconds(sig: tuple, route: str, calls: int = 30) -> float:
    a, b, out = _operands(sig)
    if route == "openblas" and not out.is_contiguous():
        return float("nan")
    from sb3_pref.gemm import bind_bmm

    fn = bind_bmm(route, a, b, out)
    fn()
    best = float("inf")
    for _ in range(3):
        t0 = time.perf_counter()
        for _ in range(calls):
            fn()
        best = min(best, (time.perf_counter() - t0) / calls)
    return best


def gemm_breakdown(workload: str) -> dict[str, float]:
    """Seconds per step spent in the routed products on each route and at the best route per product."""
    products = step_products(workload)
    per_route = {r: {sig: product_seconds(sig, r) for sig in products} for r in ROUTES}
    out = {r: sum(n * per_route[r][sig] for sig, n in products.items()) for r in ROUTES}
    out["best route per product"] = sum(
        n * min(t for t in (per_route[r][sig] for r in ROUTES) if not math.isnan(t)) for sig, n in products.items()
    )
    out["flops"] = sum(
        n * 2 * math.prod(sig[2][0]) * (sig[0][0][-1]) for sig, n in products.items()
    )  # out elements x inner dimension x 2
    return out


def interleaved(
    variants: dict[str, Callable[[], None]], steps: int, repeats: int
) -> tuple[dict[str, list[float]], list[float]]:
    """Seconds per step of each variant in each block (every variant once per block, in turn), and the big-GEMM
    rate measured at the start of each block (the floor moves with the machine's load, so each block has its own)."""
    for fn in variants.values():
        fn()  # warm-up block
    times, rates = {k: [] for k in variants}, []
    for _ in range(repeats):
        rates.append(max(big_gemm_rate(seconds=0.2).values()))
        for name, fn in variants.items():
            t0 = time.perf_counter()
            fn()
            times[name].append((time.perf_counter() - t0) / steps)
    return times, rates


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=5, help="interleaved blocks")
    parser.add_argument("--iql-steps", type=int, default=200, help="IQL steps per block")
    parser.add_argument("--reward-steps", type=int, default=20, help="reward-model steps per block")
    parser.add_argument("--out", default=str(ROOT / "benchmarks/results/speed/gemm_routes.csv"))
    args = parser.parse_args()
    # per_product times each product layout afresh in this run (a cache of its own), and its choices are printed
    cache = Path(os.environ.setdefault(ENV_CACHE, str(Path(tempfile.mkdtemp()) / "gemm_routes.json")))
    torch.set_num_threads(args.threads)

    load_start = os.getloadavg()
    rates = big_gemm_rate()
    rate = max(rates.values())
    print(f"CPU: {cpu_name()}; torch {torch.__version__}, {args.threads} thread(s); load average {load_start[0]:.2f}")
    print("1024^3 fp32 matmul: " + ", ".join(f"{k} {v / 1e9:.1f} GFLOP/s" for k, v in rates.items()))

    workloads = [
        ("IQL gradient step", iql_step_flops(256, 39, 4), iql_variants(args.iql_steps), args.iql_steps, 1, "iql"),
        ("reward-model step (3 x MR-linear)", reward_step_flops(**REWARD), reward_variants(args.reward_steps),
         args.reward_steps, math.ceil(REWARD["pairs_per_epoch"] / REWARD["batch"]), "reward"),
    ]  # fmt: skip
    rows = []
    for title, flops, variants, steps, per_epoch, kind in workloads:
        times, rates = interleaved(variants, steps, args.repeats)
        floors = [flops / r for r in rates]
        floor = flops / max(rate, *rates)
        base_name = next(iter(variants))
        base = times[base_name]
        print(f"\n{title}: {flops / 1e9:.3f} GFLOP, floor {floor * 1e3:.2f} ms at the best rate {max(rate, *rates) / 1e9:.1f}"
              f" GFLOP/s (per block: {', '.join(f'{r / 1e9:.0f}' for r in rates)})")
        if per_epoch > 1:
            print(f"  (an epoch on {REWARD['pairs_per_epoch']:,} pairs = {per_epoch} steps: floor {floor * per_epoch:.2f} s)")
        print(f"  {'variant':34s} {'median ms':>10s} {'best ms':>9s} {'x floor':>8s} {'best x floor':>13s}"
              f" {'x ' + base_name.split()[0]:>18s}")
        for name, ts in times.items():
            med, best = statistics.median(ts), min(ts)
            ratio = statistics.median(b / t for b, t in zip(base, ts, strict=True))
            x_floor = statistics.median(t / f for t, f in zip(ts, floors, strict=True))  # against its own block's floor
            print(f"  {name:34s} {med * 1e3:10.2f} {best * 1e3:9.2f} {x_floor:8.2f} {best / floor:13.2f} {ratio:17.2f}x")
            rows.append({"cpu": cpu_name(), "threads": args.threads, "load_avg_1min": f"{load_start[0]:.2f}",
                         "workload": title, "variant": name, "median_ms": f"{med * 1e3:.3f}", "best_ms": f"{best * 1e3:.3f}",
                         "floor_ms": f"{floor * 1e3:.3f}", "x_floor_median": f"{x_floor:.3f}",
                         "x_floor_best": f"{best / floor:.3f}", "speedup_vs_straightforward": f"{ratio:.3f}",
                         "epoch_s_median": f"{med * per_epoch:.3f}" if per_epoch > 1 else ""})  # fmt: skip
        gemm = gemm_breakdown(kind)
        best_fused = min(statistics.median(ts) for name, ts in times.items() if name.startswith("fused"))
        print(f"  where the time goes: the step's routed products ({gemm['flops'] / 1e9:.3f} of its "
              f"{flops / 1e9:.3f} GFLOP), each timed alone, ms per step")
        for route in (*ROUTES, "best route per product"):
            fused_med = statistics.median(times[f"fused, {route}"]) if f"fused, {route}" in times else best_fused
            print(f"    {route:32s} {gemm[route] * 1e3:8.2f}  ({gemm['flops'] / gemm[route] / 1e9:5.1f} GFLOP/s;"
                  f" rest of the step {max(fused_med - gemm[route], 0) * 1e3:.2f} ms)")
        shape_floor = gemm["best route per product"] * flops / gemm["flops"]
        print(f"  shape floor (every product at its best route's rate at its own shape): {shape_floor * 1e3:.2f} ms;"
              f" the best fused step is {best_fused / shape_floor:.2f} x that, {best_fused / floor:.2f} x the 1024^3 floor")
        for row in rows:
            if row["workload"] == title:
                row["shape_floor_ms"] = f"{shape_floor * 1e3:.3f}"
    if cache.is_file():
        for entry in json.loads(cache.read_text()).values():
            for layout, route in entry.get("routes", {}).items():
                print(f"  per_product: {layout} -> {route}")
    load_end = os.getloadavg()
    print(f"\nload average at the end: {load_end[0]:.2f} (1 min), {load_end[1]:.2f} (5 min)")
    for row in rows:
        row["load_avg_1min_end"] = f"{load_end[0]:.2f}"
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    kept = []  # the rows of other thread counts stay
    if out.is_file():
        with open(out, newline="") as fh:
            kept = [row for row in csv.DictReader(fh) if row.get("threads") != str(args.threads)]
    fields = list(rows[0])
    tmp = out.with_suffix(".tmp")
    with open(tmp, "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=fields, restval="", extrasaction="ignore")
        writer.writeheader()
        writer.writerows([*kept, *rows])
    os.replace(tmp, out)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
