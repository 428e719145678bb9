"""bf16 vs fp32, measured in one run: a reward-ensemble epoch, a PT epoch and an IQL gradient step.

MetaWorld sizes (obs 39, act 4, 25-step segments, batch 32 pairs; IQL batch 256). An epoch's time is the
difference between a (1 + epochs)-epoch fit and a 1-epoch fit, divided by epochs. Each model is timed in fp32 and
bf16 in interleaved blocks, so load from other processes hits both alike; the ratio fp32 / bf16 of each block
pair is reported (median over blocks), with the best block's seconds. The targets: >= 3x for the
reward ensemble and PT epochs, >= 1.5x for the IQL step (against the fused fp32 step).

    python benchmarks/speed/precision_speed.py [--threads 2] [--repeats 3] [--pairs 2000] [--pt-pairs 256] [--iql-steps 300]

Each block's seconds go to ``benchmarks/results/speed/precision_speed.csv`` (``harness.py``), case
``<row> | fp32`` or ``<row> | bf16``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch as th

from sb3_pref import IQL, PTReward, RewardEnsemble, ScriptedTeacher
from sb3_pref.data.dataset import OfflineDataset

sys.path.insert(0, str(Path(__file__).resolve().parent))
from harness import Recorder, add_arguments, block_order


def synthetic_dataset(n_episodes: int = 100, length: int = 500, obs_dim: int = 39, act_dim: int = 4) -> OfflineDataset:
    """Random MetaWorld-shaped episodes (shapes are what the timings depend on)."""
    rng = np.random.default_rng(0)
    episodes = []
    for _ in range(n_episodes):
        obs = rng.standard_normal((length + 1, obs_dim)).astype(np.float32)
        episodes.append({
            "observations": obs[:-1], "next_observations": obs[1:],
            "actions": rng.uniform(-1, 1, (length, act_dim)).astype(np.float32),
            "rewards": rng.uniform(0, 10, length).astype(np.float32),
            "terminals": np.zeros(length, bool), "timeouts": np.eye(1, length, length - 1, dtype=bool)[0],
        })  # fmt: skip
    return OfflineDataset.from_episodes(episodes)


def time_fit(make, prefs, n_epochs: int) -> float:
    """Seconds per epoch: a fit of ``1 + n_epochs`` epochs minus a fit of 1 epoch, over ``n_epochs``, so that the
    once-per-fit work (the pair table, the final fp32 accuracy pass) is not counted as epoch time."""
    times = []
    for epochs in (1, 1 + n_epochs):
        model = make(epochs)
        t0 = time.perf_counter()
        model.fit(prefs)
        times.append(time.perf_counter() - t0)
    return (times[1] - times[0]) / n_epochs


def time_iql(model: IQL, steps: int) -> float:
    t0 = time.perf_counter()
    model.learn(steps, log_interval=0, reset_num_timesteps=False)
    return (time.perf_counter() - t0) / steps


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=3, help="interleaved timed blocks per model and precision")
    parser.add_argument("--pairs", type=int, default=2000, help="pairs per reward-ensemble epoch")
    parser.add_argument("--epochs", type=int, default=2, help="epochs timed per block (beyond a 1-epoch fit subtracted)")
    parser.add_argument("--pt-pairs", type=int, default=256, help="pairs per PT epoch (paper size: 3 layers x 256)")
    parser.add_argument("--iql-steps", type=int, default=300, help="IQL gradient steps per timed block")
    add_arguments(parser)
    args = parser.parse_args(argv)
    th.set_num_threads(args.threads)
    load_before = os.getloadavg()[0]

    ds = synthetic_dataset()
    teacher = ScriptedTeacher(segment_length=25)
    prefs = teacher.sample(ds, n_pairs=args.pairs, segment_length=25, seed=0)
    pt_prefs = teacher.sample(ds, n_pairs=args.pt_pairs, segment_length=25, seed=1)
    keys = ("observations", "actions", "rewards", "next_observations", "terminals")
    iql_data = {k: v for k, v in ds.get_dataset().items() if k in keys}

    def ensemble(kind: str, members: int, precision: str):
        return lambda epochs: RewardEnsemble(
            kind=kind, n_members=members, n_epochs=epochs, random_state=0, precision=precision
        )

    def pt(precision: str):
        return lambda epochs: PTReward(n_epochs=epochs, random_state=0, precision=precision)

    iql = {p: IQL("MlpPolicy", None, dataset=iql_data, seed=0, device="cpu", precision=p) for p in ("fp32", "bf16")}
    for model in iql.values():
        model.learn(20, log_interval=0)  # warm-up: buffers, Adam state

    rows = {
        f"reward ensemble epoch (3 x MR-linear, {args.pairs} pairs)": (
            lambda p: time_fit(ensemble("linear", 3, p), prefs, args.epochs)),
        f"score ensemble epoch (7 x MR-exp, {args.pairs} pairs)": (
            lambda p: time_fit(ensemble("exp", 7, p), prefs, args.epochs)),
        f"PT epoch (3 layers x 256, {args.pt_pairs} pairs)": lambda p: time_fit(pt(p), pt_prefs, args.epochs),
        "IQL gradient step (fused, batch 256)": lambda p: time_iql(iql[p], args.iql_steps),
    }  # fmt: skip
    target = {"reward": 3.0, "score": 3.0, "PT": 3.0, "IQL": 1.5}
    print(f"threads {args.threads}, {args.repeats} interleaved blocks, load average {load_before:.2f} -> ", end="")
    params = {k: getattr(args, k) for k in ("threads", "repeats", "pairs", "epochs", "pt_pairs", "iql_steps")}
    rec = Recorder.from_args("precision_speed", args, params)
    results = {}
    for name, run in rows.items():
        run("fp32"), run("bf16")  # warm-up: first-call imports and allocations are not what we time
        blocks = []
        for block in range(args.repeats):  # fp32 bf16, bf16 fp32, ...: neither always runs first
            seconds = {}
            for position, precision in enumerate(block_order(["fp32", "bf16"], block)):
                seconds[precision] = run(precision)
                rec.add(f"{name} | {precision}", seconds[precision], block, position)
            blocks.append((seconds["fp32"], seconds["bf16"]))
        results[name] = blocks
    print(f"{os.getloadavg()[0]:.2f}")
    print(f"{'':52s}{'fp32':>10s}{'bf16':>10s}{'fp32/bf16':>11s}  target")
    for name, blocks in results.items():
        f32, b16 = min(b[0] for b in blocks), min(b[1] for b in blocks)
        ratio = float(np.median([a / b for a, b in blocks]))
        unit = "ms" if "step" in name else "s"
        scale = 1e3 if unit == "ms" else 1.0
        goal = target[name.split()[0]]
        print(f"{name:52s}{f32 * scale:8.2f}{unit:>2s}{b16 * scale:8.2f}{unit:>2s}{ratio:10.2f}x  >= {goal:.1f}x "
              f"{'met' if ratio >= goal else 'NOT met'}")  # fmt: skip
    print("seconds: best block; ratio: median over blocks of fp32 / bf16 timed back to back")
    print(rec.header())
    rec.write()
    return 0


if __name__ == "__main__":
    sys.exit(main())
