"""d3rlpy's IQL gradient step, timed on request: the other side of ``iql_throughput.py --d3rlpy-python``.

d3rlpy 2.8.1 pins gymnasium 1.0, which our environment cannot take, so it lives in a venv of its own and this
script runs there (it imports nothing from sb3_pref). It builds ``d3rlpy.algos.IQL`` with d3rlpy's defaults, which
are the paper's (2 x 256 MLPs, lr 3e-4, batch 256, expectile 0.7, temperature 3, 2 critics), on the random dataset
of ``iql_throughput.make_data``, then answers each line ``N`` on stdin with one line ``wall_s_per_step
cpu_s_per_step`` for N gradient steps (batch sampling included, as in ``algo.fit``). Between requests it waits on
stdin, so it takes no CPU while the other implementation is timed.

    python benchmarks/speed/d3rlpy_worker.py --threads 2 [--batch 256 --obs-dim 39 --act-dim 4]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch as th

sys.path.insert(0, str(Path(__file__).resolve().parent))
from iql_throughput import make_data  # numpy and torch only: importable from d3rlpy's venv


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
