"""The LiRE-style buffers' record: one row per buffer (its dataset card's ``lire`` block) in
``benchmarks/results/lire_buffers.csv``, beside LiRE's figures, and a check of a regenerated buffer's fingerprint.

    python benchmarks/analysis/lire_buffers.py record /work/lire_runs/button-press-topdown-lire-s0.npz \\
        --seconds 2700 --machine "AMD EPYC (AVX2), load 6"
    python benchmarks/analysis/lire_buffers.py check /path/to/regenerated.npz   # against the committed fingerprint

LiRE's figures (reference facts): 3 SAC (PEBBLE) runs per task, each cut to its first q x 100k transitions; of its
box-close buffer (2.4M transitions) about 8 % of the episodes succeed; the other tasks' success shares are not
published.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

import numpy as np

from sb3_pref.data import OfflineDataset
from sb3_pref.data.collect.cache import card_path
from sb3_pref.data.collect.lire import LIRE_Q, LIRE_RUNS, LIRE_UNIT
from sb3_pref.utils import DataError, atomic_path

CSV = Path(__file__).resolve().parents[2] / "benchmarks" / "results" / "lire_buffers.csv"
COLUMNS = ["env", "seed", "runs", "q", "transitions", "episodes", "success_fraction", "success_50_step",
           "return_hist_counts", "return_hist_edges", "fingerprint", "cut50_episodes", "cut50_success_fraction",
           "cut50_fingerprint", "collect_seconds", "machine",
           "lire_transitions", "lire_success_fraction"]  # fmt: skip
LIRE_SUCCESS = {"box-close": 0.08}  # "only ~8 % of episodes reach success at any step"


def _row(npz: Path, seconds: float | None, machine: str) -> dict[str, str]:
    card_file = card_path(npz)
    if not card_file.is_file():
        raise DataError("no dataset card beside the buffer", card_file)
    card = json.loads(card_file.read_text())
    lire = card.get("lire")
    if not isinstance(lire, dict):
        raise DataError("the card has no 'lire' block (not made by sb3-pref collect --lire)", card_file)
    env = card["env"]
    hist = lire["return_histogram"]
    # the protocol's other cut: the buffer up to its SAC's 50 % point (the episodes ending there)
    cut = {"cut50_episodes": "", "cut50_success_fraction": "", "cut50_fingerprint": ""}
    if lire["success_50_step"] is not None:
        data = OfflineDataset.load(npz)
        n = int(np.searchsorted(np.cumsum(data.episode_lengths), lire["success_50_step"]) + 1)
        part = data.subset(np.arange(n))
        cut = {"cut50_episodes": str(n), "cut50_success_fraction": f"{part.episode_successes.mean():.4f}",
               "cut50_fingerprint": part.fingerprint()}  # fmt: skip
    return {
        "env": env, "seed": str(card["seed"]), "runs": str(lire["runs"]), "q": f"{lire['q']:g}",
        "transitions": str(lire["transitions"]), "episodes": str(lire["episodes"]),
        "success_fraction": f"{lire['success_fraction']:.4f}",
        "success_50_step": "" if lire["success_50_step"] is None else str(lire["success_50_step"]),
        "return_hist_counts": " ".join(map(str, hist["counts"])),
        "return_hist_edges": " ".join(f"{e:.1f}" for e in hist["edges"]),
        "fingerprint": lire["fingerprint"], **cut,
        "collect_seconds": "" if seconds is None else f"{seconds:.0f}", "machine": machine,
        "lire_transitions": str(int(LIRE_Q[env] * LIRE_UNIT * LIRE_RUNS)),
        "lire_success_fraction": "" if env not in LIRE_SUCCESS else f"{LIRE_SUCCESS[env]:.2f}",
    }  # fmt: skip


def _read() -> list[dict[str, str]]:
    if not CSV.is_file():
        return []
    with open(CSV, newline="") as f:
        return list(csv.DictReader(f))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    rec = sub.add_parser("record", help="add or replace the buffer's row (by env, seed, runs)")
    rec.add_argument("npz", type=Path)
    rec.add_argument("--seconds", type=float, default=None, help="the collection's wall time, if the card has none")
    rec.add_argument("--machine", default="", help="CPU and load during the collection")
    chk = sub.add_parser("check", help="compare a regenerated buffer's fingerprint with the committed row")
    chk.add_argument("npz", type=Path)
    args = p.parse_args(argv)
    try:
        if args.cmd == "record":
            card = json.loads(card_path(args.npz).read_text()) if card_path(args.npz).is_file() else {}
            row = _row(args.npz, args.seconds if args.seconds is not None else card.get("collect_seconds"), args.machine)
            key = (row["env"], row["seed"], row["runs"])
            rows = [r for r in _read() if (r["env"], r["seed"], r["runs"]) != key] + [row]
            with atomic_path(CSV) as tmp, open(tmp, "w", newline="") as f:
                w = csv.DictWriter(f, fieldnames=COLUMNS)
                w.writeheader()
                w.writerows(sorted(rows, key=lambda r: (r["env"], int(r["seed"]), int(r["runs"]))))
            print(",".join(row[c] for c in COLUMNS))
            return 0
        ds = OfflineDataset.load(args.npz)
        env, seed = ds.metadata.get("env"), str(ds.metadata.get("seed"))
        want = [r for r in _read() if r["env"] == env and r["seed"] == seed]
        if not want:
            raise DataError(f"no committed row for {env} seed {seed}", CSV)
        got = ds.fingerprint()
        ok = any(r["fingerprint"] == got for r in want)
        print(f"{env} seed {seed}: fingerprint {got} {'matches' if ok else 'DIFFERS from ' + want[0]['fingerprint']}")
        return 0 if ok else 1
    except (DataError, OSError, KeyError, ValueError) as exc:
        print(f"lire_buffers.py: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
