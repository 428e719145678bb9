"""d3rlpy's IQL gradient step, timed on request: the other side of ``iql_throughput.py --d3rlpy-python``.

d3rlpy 2.8.1 pins gymnasium 1.0, which our environment cannot take, so it lives in a venv of its own and this
script runs there (it imports nothing from sb3_pref). It builds ``d3rlpy.algos.IQL`` with d3rlpy's defaults, which
are the paper's (2 x 256 MLPs, lr 3e-4, batch 256, expectile 0.7, temperature 3, 2 critics), on the same random
dataset as ``iql_throughput.make_data`` (same numpy seed and draws), then answers each line ``N`` on stdin with
one line ``wall_s_per_step cpu_s_per_step`` for N gradient steps (batch sampling included, as in
``algo.fit``). Between requests it waits on stdin, so it takes no CPU while the other implementation is timed.

    python benchmarks/speed/d3rlpy_worker.py --threads 2 [--batch 256 --obs-dim 39 --act-dim 4]
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np
import torch as th


def make_data(n: int, obs_dim: int, act_dim: int, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)  # the draws of iql_throughput.make_data, in its order
    return {
        "observations": rng.standard_normal((n, obs_dim)).astype(np.float32),
        "actions": rng.uniform(-1, 1, (n, act_dim)).astype(np.float32),
        "rewards": rng.uniform(0, 2, n).astype(np.float32),
        "next_observations": rng.standard_normal((n, obs_dim)).astype(np.float32),
        "terminals": (rng.random(n) < 0.01).astype(np.float32),
    }


def main() -> int:
    import d3rlpy

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--obs-dim", type=int, default=39)
    parser.add_argument("--act-dim", type=int, default=4)
    args = parser.parse_args()
    th.set_num_threads(args.threads)
    data = make_data(100_000, args.obs_dim, args.act_dim)
    timeouts = np.zeros_like(data["terminals"])
    timeouts[-1] = 1.0  # d3rlpy drops a last episode that neither terminates nor times out
    dataset = d3rlpy.dataset.MDPDataset(
        observations=data["observations"], actions=data["actions"], rewards=data["rewards"],
        terminals=data["terminals"], timeouts=timeouts,
    )  # fmt: skip
    algo = d3rlpy.algos.IQLConfig(batch_size=args.batch).create(device="cpu:0")
    algo.build_with_dataset(dataset)
    for _ in range(20):
        algo.update(dataset.sample_transition_batch(args.batch))
    print(f"ready d3rlpy {d3rlpy.__version__} torch {th.__version__}", flush=True)
    for line in sys.stdin:
        steps = int(line)
        t0, c0 = time.perf_counter(), time.process_time()
        for _ in range(steps):
            algo.update(dataset.sample_transition_batch(args.batch))
        print(f"{(time.perf_counter() - t0) / steps} {(time.process_time() - c0) / steps}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
