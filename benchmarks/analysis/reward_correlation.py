"""Pearson correlation of each benchmark run's learned reward with the ground-truth reward (the paper's Table 12).

For every finished run of a ``zoo/benchmark.py`` output folder that saved a reward model (``reward_model.pt``:
MR-linear, MR-exp, PT, OPRL), relabels the run's own dataset (as ``config.yml`` resolves it, from the
``$SB3_PREF_DATA`` cache) with that model and correlates the per-step rewards with the GT rewards over all
episodes. It also gives how well the learned return ranks the successful episodes first (the success fraction of
the 10 % of episodes with the highest learned return, and the correlation of learned return with success;
``OfflineDataset.return_success_figures``, the dataset card's figures for the GT return), and the reward's shape:
its spread and 95th percentile, and the mean standardised reward of the steps flagged successful and of the steps
of failing episodes (how far the reward lifts success above everything else, in the reward's own standard
deviations), the mean Pearson within an episode (how well the reward orders the steps of one episode, whatever
its level against other episodes), and, for an ensemble, how far its members disagree (the mean over steps of
their standard deviation). Writes ``<out>/reward_correlation.csv`` (or ``--results``) and prints mean +/- std
over seeds per task and method (``sb3_pref.zoo.analysis.reward_correlation``).

    python benchmarks/analysis/reward_correlation.py --out logs/benchmark-other
    python benchmarks/analysis/reward_correlation.py --out logs/benchmark/grid --envs sweep dial-turn --results shape.csv
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from sb3_pref.utils import atomic_path
from sb3_pref.zoo.analysis import reward_correlation, summarize_correlation


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", required=True, help="a zoo/benchmark.py output folder")
    parser.add_argument("--envs", nargs="+", help="only these tasks (default: every task under --out)")
    parser.add_argument("--results", type=Path, help="the CSV written (default: <out>/reward_correlation.csv)")
    args = parser.parse_args(argv)
    out = Path(args.out)
    results = args.results or out / "reward_correlation.csv"
    try:
        table = reward_correlation(out, args.envs, log=lambda line: print(line, flush=True))
    except ValueError as exc:
        print(f"reward_correlation.py: error: {exc}", file=sys.stderr)
        return 2
    with atomic_path(results) as tmp:
        table.to_csv(tmp, index=False)
    print(summarize_correlation(table).to_string())
    print(f"-> {results}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
