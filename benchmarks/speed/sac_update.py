"""Fused SAC update (sb3_pref.algos.sac.SAC) against SB3's SAC.train(), per gradient step, measured in one run.

MetaWorld sizes and collect.py's SAC setting: obs 39, act 4, SB3 SAC defaults (net_arch [256, 256], batch 256,
2 critics, ent_coef 'auto', tau 0.005, gradient_steps 1). Both models start from the same weights and a replay
buffer of random transitions; each round times ``--steps`` calls of ``train(1, 256)`` (what ``learn`` calls every
env step) on SB3's model, then on the fused one, so load from other processes hits both alike. Prints the
median ms per update of each (wall, and this process's CPU time, which a shared machine's other processes
inflate less), the ratios SB3 / fused per round (median, min, max), the compute floor (the fused step's matmul
FLOPs, ``sac_step_flops``, over the rate of a 1024^3 fp32 ``torch.mm`` at the same thread count, measured before
and after the rounds), the CPU and the load average, and adds one row per round to ``--csv`` (rows of other thread
counts are kept). ``--gemm mkl per_product``: one fused model per GEMM route (sb3_pref/gemm.py), timed in the same
rounds against the same SB3 model, a row per round and route.

    python benchmarks/speed/sac_update.py [--threads 1] [--rounds 15] [--steps 20] [--gemm ROUTE ...] [--csv PATH]
    python benchmarks/speed/sac_update.py --threads 2 --breakdown 200   # where the fused update's time goes
"""

from __future__ import annotations

import argparse
import csv
import os
import platform
import subprocess
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch as th

DEFAULT_CSV = Path(__file__).resolve().parents[1] / "results" / "speed" / "sac_update.csv"
FIELDS = ["round", "sb3_ms", "fused_ms", "ratio", "sb3_cpu_ms", "fused_cpu_ms", "cpu_ratio", "threads", "batch_size",
          "cpu", "load_before", "load_after", "floor_ms", "gemm"]  # fmt: skip


def sac_step_flops(batch: int, obs_dim: int, act_dim: int, hidden: int = 256, n_critics: int = 2) -> int:
    """Matmul FLOPs of the least work one SAC update needs (what the fused update does): the actor on obs and
    next_obs, the target critics, the online critics forward and backward, the updated critics on the actor's
    actions and their backward to the action only (one critic per sample: the minimum), the actor's backward."""
    from iql_throughput import linear_flops

    q, pi = [obs_dim + act_dim, hidden, hidden, 1], [obs_dim, hidden, hidden, 2 * act_dim]
    q_f, q_b = linear_flops(batch, q, False)
    pi_f2, _ = linear_flops(2 * batch, pi, False)
    _, pi_b = linear_flops(batch, pi, False)
    to_action = 2 * batch * (hidden + hidden * hidden + hidden * act_dim)
    return pi_f2 + n_critics * (q_f + (q_f + q_b) + q_f) + to_action + pi_b


class _MetaWorldShaped(gym.Env):
    """Only the spaces matter: the update never steps the env."""

    observation_space = gym.spaces.Box(-np.inf, np.inf, (39,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (4,), np.float32)

    def reset(self, *, seed=None, options=None):
        return np.zeros(39, np.float32), {}

    def step(self, action):
        return np.zeros(39, np.float32), 0.0, False, False, {}


def make_model(cls: type, n: int = 10_000, **kw):
    """A SAC model (seed 0, the same initial weights for any ``cls``) with ``n`` random transitions buffered."""
    from stable_baselines3.common.logger import configure

    model = cls("MlpPolicy", _MetaWorldShaped(), seed=0, device="cpu", buffer_size=n, **kw)
    model.set_logger(configure(None, [""]))
    rng, rb = np.random.default_rng(0), model.replay_buffer
    rb.observations[:] = rng.standard_normal(rb.observations.shape)
    rb.next_observations[:] = rng.standard_normal(rb.next_observations.shape)
    rb.actions[:] = rng.uniform(-1, 1, rb.actions.shape)
    rb.rewards[:] = rng.uniform(0, 10, rb.rewards.shape)
    rb.full = True
    return model


def cpu_name() -> str:
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, check=True).stdout
        for line in out.splitlines():
            if line.startswith("Model name"):
                return line.split(":", 1)[1].strip()
    except (OSError, subprocess.CalledProcessError):
        pass
    return platform.processor() or "unknown"


def time_steps(model, steps: int, batch_size: int) -> tuple[float, float]:
    """Wall and CPU (this process's) seconds per ``train(1, batch_size)`` call."""
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(steps):
        model.train(1, batch_size)
    return (time.perf_counter() - t0) / steps, (time.process_time() - c0) / steps


def product_breakdown(model, updates: int, batch_size: int) -> tuple[list[dict], float]:
    """The matrix products of ``updates`` calls of ``model.train(1, batch_size)``, from a torch profile: per product
    shape, its calls and milliseconds per update and its GFLOP/s; and the profiled milliseconds per update. The
    actor loss's backward runs each sample through the critic that is its minimum, so those products' row counts
    vary from update to update: they are summed into one row per shape pattern, with ``k`` for the rows."""
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU], record_shapes=True) as prof:
        t0 = time.perf_counter()
        for _ in range(updates):
            model.train(1, batch_size)
        wall = (time.perf_counter() - t0) / updates
    obs_dim, act_dim = model.observation_space.shape[0], model.action_space.shape[0]
    rows: dict[str, dict] = {}
    for event in prof.key_averages(group_by_input_shape=True):
        if event.key not in ("aten::mm", "aten::bmm") or len(event.input_shapes) < 2:
            continue
        a, b = event.input_shapes[:2]
        batch = a[0] if event.key == "aten::bmm" else 1
        m, k, n = a[-2], a[-1], b[-1]
        shape = f"{batch} x " if event.key == "aten::bmm" else ""
        # fewer rows than the batch: one critic's share of it, unless the heads' (2 act) or a first layer's (obs + 1)
        varies = event.key == "aten::mm" and m < batch_size and m not in (2 * act_dim, obs_dim + 1)
        shape += f"{'k' if varies else m} x {k} x {n}"
        row = rows.setdefault(shape, {"product": event.key[6:], "shape": shape, "calls": 0, "ms": 0.0, "flop": 0.0})
        row["calls"] += event.count / updates
        row["ms"] += event.self_cpu_time_total / 1e3 / updates
        row["flop"] += 2.0 * batch * m * k * n * event.count / updates
    out = sorted(rows.values(), key=lambda r: -r["ms"])
    for row in out:
        row["gflops"] = row["flop"] / (row["ms"] * 1e6)
    return out, wall * 1e3


def print_breakdown(model, updates: int, batch_size: int, rate: float) -> None:
    rows, profiled_ms = product_breakdown(model, updates, batch_size)
    plain_ms = 1e3 * time_steps(model, updates, batch_size)[0]
    total = sum(r["ms"] for r in rows)
    flop = sum(r["flop"] for r in rows)
    print(f"the fused update's products ({updates} updates profiled; GFLOP/s against {rate / 1e9:.1f} for 1024^3):")
    print("| product | shape (batch x m x k x n) | calls per update | ms per update | GFLOP/s |")
    print("|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['product']} | {r['shape']} | {r['calls']:.1f} | {r['ms']:.3f} | {r['gflops']:.1f} |")
    print(f"products: {total:.2f} ms per update ({flop / 1e9:.3f} GFLOP, {flop / (total * 1e6):.1f} GFLOP/s); the update "
          f"timed without the profiler: {plain_ms:.2f} ms (profiled {profiled_ms:.2f} ms), so the rest (elementwise "
          f"work, Adam, sampling, Python) is about {plain_ms - total:.2f} ms")  # fmt: skip


def main() -> None:
    from stable_baselines3 import SAC as SB3SAC

    from sb3_pref.algos.sac import SAC

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--rounds", type=int, default=15)
    parser.add_argument("--steps", type=int, default=20, help="train(1, batch) calls per model per round")
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--csv", type=Path, default=DEFAULT_CSV)
    parser.add_argument("--gemm", nargs="+", default=["mkl"], metavar="ROUTE",
                        help="the fused update's GEMM routes to time (sb3_pref/gemm.py; default mkl)")  # fmt: skip
    parser.add_argument("--breakdown", type=int, default=0, metavar="UPDATES",
                        help="instead of the rounds: profile UPDATES fused updates and print where their time goes, "
                             "product by product (nothing is written)")  # fmt: skip
    args = parser.parse_args()
    for name in ("threads", "rounds", "steps", "batch_size"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    from sb3_pref.gemm import GEMM_CHOICES

    for route in args.gemm:
        if route not in GEMM_CHOICES:
            parser.error(f"--gemm: unknown route {route!r}; choose from {', '.join(GEMM_CHOICES)}")
    th.set_num_threads(args.threads)
    if args.breakdown < 0:
        parser.error(f"--breakdown must be >= 1, got {args.breakdown}")
    if args.breakdown:
        from iql_throughput import sgemm_rate

        model = make_model(SAC)
        model.gemm = args.gemm[0]
        time_steps(model, 20, args.batch_size)
        print(f"CPU: {cpu_name()}; torch threads {args.threads}; load average {os.getloadavg()[0]:.2f} (1 min)")
        print_breakdown(model, args.breakdown, args.batch_size, sgemm_rate())
        return
    models = {"sb3": make_model(SB3SAC)}
    for route in args.gemm:
        models[route] = make_model(SAC)
        models[route].gemm = route
    for model in models.values():  # warm-up: optimizer state, buffers, allocator
        time_steps(model, 5, args.batch_size)
    from iql_throughput import sgemm_rate

    rate = sgemm_rate()
    load_before = os.getloadavg()
    rows = []
    for r in range(args.rounds):
        t = {name: time_steps(model, args.steps, args.batch_size) for name, model in models.items()}
        for route in args.gemm:
            rows.append({"round": r, "sb3_ms": 1e3 * t["sb3"][0], "fused_ms": 1e3 * t[route][0],
                         "ratio": t["sb3"][0] / t[route][0], "sb3_cpu_ms": 1e3 * t["sb3"][1],
                         "fused_cpu_ms": 1e3 * t[route][1], "cpu_ratio": t["sb3"][1] / t[route][1],
                         "gemm": route})  # fmt: skip
    load_after = os.getloadavg()
    rate = max(rate, sgemm_rate())
    floor = sac_step_flops(args.batch_size, 39, 4) / rate
    cpu = cpu_name()
    print(f"CPU: {cpu}; torch threads {args.threads}; load average before {load_before[0]:.2f}, "
          f"after {load_after[0]:.2f} (1 min); {args.rounds} rounds x {args.steps} updates, "
          f"batch {args.batch_size}")  # fmt: skip
    print(f"SB3 SAC.train: {np.median([r['sb3_ms'] for r in rows]):.2f} ms/update wall, "
          f"{np.median([r['sb3_cpu_ms'] for r in rows]):.2f} ms CPU (medians over rounds)")  # fmt: skip
    print(f"compute floor: {sac_step_flops(args.batch_size, 39, 4) / 1e9:.3f} GFLOP at {rate / 1e9:.1f} GFLOP/s = "
          f"{floor * 1e3:.2f} ms; SB3 / floor = {np.median([r['sb3_ms'] for r in rows]) / (floor * 1e3):.2f} "
          "(the most any update can gain here)")  # fmt: skip
    for route in args.gemm:
        mine = [r for r in rows if r["gemm"] == route]
        ratios, cpu_ratios = np.array([r["ratio"] for r in mine]), np.array([r["cpu_ratio"] for r in mine])
        fused_ms = np.median([r["fused_ms"] for r in mine])
        print(f"fused SAC.train, gemm {route}: {fused_ms:.2f} ms/update wall "
              f"({fused_ms / (floor * 1e3):.2f} x floor), {np.median([r['fused_cpu_ms'] for r in mine]):.2f} ms CPU; "
              f"SB3 / fused {np.median(ratios):.2f}x wall median (min {ratios.min():.2f}, max {ratios.max():.2f}), "
              f"{np.median(cpu_ratios):.2f}x CPU")  # fmt: skip
    args.csv.parent.mkdir(parents=True, exist_ok=True)
    kept = []
    if args.csv.is_file():
        with open(args.csv, newline="") as f:
            kept = [row for row in csv.DictReader(f) if row.get("threads") != str(args.threads)]
    tmp = args.csv.with_name(args.csv.name + ".tmp")
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=FIELDS, restval="")
        w.writeheader()
        w.writerows({k: row.get(k, "") for k in FIELDS} for row in kept)
        for row in rows:
            w.writerow({**{k: (round(v, 4) if isinstance(v, float) else v) for k, v in row.items()},
                        "threads": args.threads, "batch_size": args.batch_size, "cpu": cpu,
                        "load_before": round(load_before[0], 2), "load_after": round(load_after[0], 2),
                        "floor_ms": round(floor * 1e3, 4)})  # fmt: skip
    os.replace(tmp, args.csv)
    print(f"wrote {args.csv}")


if __name__ == "__main__":
    main()
