"""Does a SAC replay buffer depend on torch's thread count? (docs/benchmark.md, "The walker-walk dataset").

Collects the same seed's SAC buffer once per ``--threads`` entry (``collect_dataset(..., torch_threads=t)``, each
into a temporary folder, nothing cached) and prints, for each, the first step whose action differs from the first
entry's, or that the arrays are identical::

    python benchmarks/speed/sac_threads.py --env walker-walk --steps 4000 --threads 1 1 2   # ~4 min a buffer
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

from sb3_pref.data.collect import collect_dataset
from sb3_pref.data.dataset import OfflineDataset

ARRAYS = ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts")


def first_difference(a: OfflineDataset, b: OfflineDataset) -> int | None:
    """The first row where any of ``ARRAYS`` differs (a different length counts from the shorter end), else None."""
    n = min(len(a), len(b))
    rows = [np.nonzero(np.any((getattr(a, k)[:n] != getattr(b, k)[:n]).reshape(n, -1), axis=1))[0] for k in ARRAYS]
    first = min((int(r[0]) for r in rows if len(r)), default=None)
    return first if first is not None or len(a) == len(b) else n


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="walker-walk")
    p.add_argument("--steps", type=int, default=4000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, nargs="+", default=[1, 1, 2], help="torch threads of each collection")
    p.add_argument("--learning-starts", type=int, help="SAC's learning_starts (default: collect's, steps // 10)")
    p.add_argument("--max-episode-steps", type=int)
    args = p.parse_args(argv)
    bad = [t for t in args.threads if t < 1]
    if bad:  # before any collection, not after the first
        print(f"sac_threads.py: error: --threads: a thread count must be >= 1, got {bad[0]}", file=sys.stderr)
        return 2
    sac = {} if args.learning_starts is None else {"learning_starts": args.learning_starts}
    env_kwargs = {} if args.max_episode_steps is None else {"max_episode_steps": args.max_episode_steps}
    buffers = []
    with tempfile.TemporaryDirectory() as tmp:
        for i, t in enumerate(args.threads):
            try:
                buffers.append(collect_dataset(args.env, source="sac", n_steps=args.steps, seed=args.seed, torch_threads=t,
                                               sac_kwargs=sac, env_kwargs=env_kwargs, out=Path(tmp) / f"{i}.npz",
                                               progress=False, verbose=False))  # fmt: skip
            except (ValueError, TypeError) as exc:
                print(f"sac_threads.py: error: {exc}", file=sys.stderr)
                return 2
    for t, ds in zip(args.threads, buffers, strict=True):
        step = first_difference(buffers[0], ds)
        what = "identical arrays" if step is None else f"first different at step {step}"
        print(f"{args.env} seed {args.seed}, {t} torch thread(s): {what} (against {args.threads[0]} thread(s))")
    return 0


if __name__ == "__main__":
    sys.exit(main())
