"""Does the fused SAC learn as SB3's SAC does? Training success against env steps, per seed, for both updates.

collect.py's SAC setting (``SAC("MlpPolicy", env, seed=seed)``, SB3 defaults, ``learning_starts`` = min(1000,
steps // 10), buffer = steps, 1 torch thread) on a MetaWorld task with its ground-truth reward, once with SB3's
``train()`` (``sb3``) and once with the fused update (``fused``, sb3_pref.algos.sac.SAC), for each seed. Every
``--every`` env steps a row goes to ``--csv``: the update, the seed, the step, the finished training episodes,
the success fraction of the last ``--window`` of them (what ``collect --until-success`` stops on) and of all of
them, and ``wall_s``, the seconds since this invocation took the run up. The two updates agree to fp32 rounding
per step (tests/test_sac_fused.py), so their runs part after a while, as two thread counts' would; the question
is whether success against steps agrees within the spread over seeds.

Resumable: after every ``--every`` steps each run saves its model and replay buffer under ``--state-dir`` (a
kill at any point leaves a whole checkpoint), and a restarted command goes on from the last one (SB3's ``load``;
the RNG and the env episode in progress restart there, so a resumed run is a valid run, not the bytes of an
uninterrupted one). Finished runs are skipped.

    python benchmarks/analysis/sac_fused_parity.py [--env button-press-topdown] [--seeds 0 1 2]
        [--steps 300000] [--every 10000] [--window 10] [--updates sb3 fused] [--csv PATH] [--state-dir DIR]
    python benchmarks/analysis/sac_fused_parity.py --summary [--csv PATH] [--every 10000]

``--summary`` runs nothing: from the CSV it prints, every ``--every`` steps, each update's success over the last
``--window`` episodes and over all episodes so far (mean and sample std over the seeds, ddof = 1), the paired
difference fused - SB3, and for each seed the first logged step at which the last-window success reached 0.5.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import torch as th

RESULTS = Path(__file__).resolve().parents[1] / "results"
FIELDS = ["update", "seed", "step", "episodes", "success_last_window", "success_all", "window", "wall_s"]


class _Successes:
    """Per finished training episode: did it succeed at any step (MetaWorld's ``info['success']``)."""

    def __init__(self) -> None:
        self.done: list[bool] = []
        self.current = False

    def callback(self):
        from stable_baselines3.common.callbacks import BaseCallback

        owner = self

        class Track(BaseCallback):
            def _on_step(self) -> bool:
                for info, done in zip(self.locals["infos"], self.locals["dones"], strict=True):
                    owner.current |= bool(info.get("success", info.get("is_success", False)))
                    if done:
                        owner.done.append(owner.current)
                        owner.current = False
                return True

        return Track()


def _read_rows(path: Path) -> list[dict[str, str]]:
    if not path.exists():
        return []
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _append_row(path: Path, row: dict) -> None:
    new = not path.exists()
    with open(path, "a", newline="") as f:
        w = csv.DictWriter(f, fieldnames=FIELDS)
        if new:
            w.writeheader()
        w.writerow(row)
        f.flush()
        os.fsync(f.fileno())


def _row(update: str, seed: int, step: int, done: list[bool], window: int, wall: float | str) -> dict:
    last = done[-window:]
    return {"update": update, "seed": seed, "step": step, "episodes": len(done),
            "success_last_window": round(float(np.mean(last)), 4) if last else "",
            "success_all": round(float(np.mean(done)), 4) if done else "", "window": window, "wall_s": wall}  # fmt: skip


def _save_chunk(run_dir: Path, model, done: list[bool]) -> None:
    """The model, its replay buffer and the episode successes in ``chunk-<step>/``, then ``latest`` (written to a
    temporary name and renamed) names it: a kill at any point leaves the previous chunk as the one to resume."""
    chunk = run_dir / f"chunk-{model.num_timesteps}"
    chunk.mkdir(parents=True, exist_ok=True)
    model.save(chunk / "model.zip")
    model.save_replay_buffer(chunk / "buffer.pkl")
    (chunk / "successes.json").write_text(json.dumps({"done": done}))
    tmp = run_dir / "latest.tmp"
    tmp.write_text(chunk.name)
    os.replace(tmp, run_dir / "latest")
    for old in run_dir.glob("chunk-*"):
        if old != chunk:
            shutil.rmtree(old)


def run_one(env_name: str, update: str, seed: int, steps: int, every: int, window: int, csv_path: Path,
            state_dir: Path) -> None:  # fmt: skip
    from stable_baselines3 import SAC as SB3SAC

    from sb3_pref.algos.sac import SAC as FusedSAC
    from sb3_pref.envs import make_env

    cls = FusedSAC if update == "fused" else SB3SAC
    run_dir = state_dir / f"{update}-s{seed}"
    done_rows = [r for r in _read_rows(csv_path) if r["update"] == update and int(r["seed"]) == seed]
    logged = max((int(r["step"]) for r in done_rows), default=0)
    if logged >= steps:
        print(f"{update} seed {seed}: done ({logged} steps)")
        return
    env = make_env(env_name, seed=seed)
    tracker = _Successes()
    latest = run_dir / "latest"
    if latest.exists():
        chunk = run_dir / latest.read_text().strip()
        model = cls.load(chunk / "model.zip", env=env, device="cpu")
        model.load_replay_buffer(chunk / "buffer.pkl")
        tracker.done = json.loads((chunk / "successes.json").read_text())["done"]
        if model.num_timesteps < logged:
            sys.exit(f"{chunk}: the saved run is at step {model.num_timesteps}, {csv_path} at {logged}; remove the "
                     f"run's rows or {run_dir} to go on")  # fmt: skip
        if model.num_timesteps > logged:  # killed between the checkpoint and its row
            _append_row(csv_path, _row(update, seed, model.num_timesteps, tracker.done, window, ""))
        print(f"{update} seed {seed}: resuming at step {model.num_timesteps}")
    else:
        if logged:
            sys.exit(f"{csv_path} has rows of {update} seed {seed} but {run_dir} holds no checkpoint; remove them")
        model = cls("MlpPolicy", env, seed=seed, verbose=0, device="cpu",
                    learning_starts=min(1000, max(1, steps // 10)), buffer_size=max(steps, 1))  # fmt: skip
    t0 = time.perf_counter()
    while model.num_timesteps < steps:
        model.learn(min(every, steps - model.num_timesteps), callback=tracker.callback(), reset_num_timesteps=False)
        _save_chunk(run_dir, model, tracker.done)
        row = _row(update, seed, model.num_timesteps, tracker.done, window, round(time.perf_counter() - t0, 1))
        _append_row(csv_path, row)
        print(f"{update} seed {seed}: step {row['step']}, {row['episodes']} episodes, success (last {window}) "
              f"{row['success_last_window']}, {row['wall_s']} s")  # fmt: skip
    env.close()


def summary(rows: list[dict[str, str]], every: int) -> str:
    """The markdown tables of ``--summary`` (see the module docstring)."""
    runs: dict[tuple[str, int], dict[int, dict[str, str]]] = {}
    for r in rows:
        runs.setdefault((r["update"], int(r["seed"])), {})[int(r["step"])] = r
    seeds = sorted({seed for update, seed in runs if (("sb3", seed) in runs and ("fused", seed) in runs)})
    if not seeds:
        return "No seed has rows of both updates yet."
    last = min(max(runs[(u, s)]) for u in ("sb3", "fused") for s in seeds)
    steps = [t for t in range(every, last + 1, every) if all(t in runs[(u, s)] for u in ("sb3", "fused") for s in seeds)]

    def cell(values: list[float]) -> str:
        return f"{np.mean(values):.2f} ± {np.std(values, ddof=1):.2f}" if len(values) > 1 else f"{values[0]:.2f} (n=1)"

    out = [f"Seeds {', '.join(map(str, seeds))} (mean ± sample std over seeds, ddof = 1); success of the last "
           f"{rows[0]['window']} finished episodes / of all finished episodes so far:", "",
           "| step | SB3, last window | fused, last window | fused - SB3 | SB3, all | fused, all | fused - SB3 |",
           "|---|---|---|---|---|---|---|"]  # fmt: skip
    for t in steps:
        cols = []
        for key in ("success_last_window", "success_all"):
            v = {u: [float(runs[(u, s)][t][key] or 0.0) for s in seeds] for u in ("sb3", "fused")}
            cols += [cell(v["sb3"]), cell(v["fused"]), cell([f - b for f, b in zip(v["fused"], v["sb3"], strict=True)])]
        out.append(f"| {t:,} | " + " | ".join(cols) + " |")
    out += ["", "| seed | SB3: first step at 0.5 (last window) | fused |", "|---|---|---|"]
    for s in seeds:
        first = []
        for u in ("sb3", "fused"):
            hit = [t for t in sorted(runs[(u, s)]) if float(runs[(u, s)][t]["success_last_window"] or 0) >= 0.5]
            first.append(f"{hit[0]:,}" if hit else f"not by {max(runs[(u, s)]):,}")
        out.append(f"| {s} | {first[0]} | {first[1]} |")
    return "\n".join(out)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="button-press-topdown")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--steps", type=int, default=300_000)
    p.add_argument("--every", type=int, default=10_000, help="env steps between CSV rows and checkpoints")
    p.add_argument("--window", type=int, default=10, help="finished episodes the success fraction looks at")
    p.add_argument("--updates", nargs="+", choices=("sb3", "fused"), default=["sb3", "fused"])
    p.add_argument("--csv", type=Path, default=RESULTS / "sac_fused_parity.csv")
    p.add_argument("--state-dir", type=Path, default=None, help="checkpoints (default: beside --csv, <csv>.state)")
    p.add_argument("--summary", action="store_true", help="print the comparison from --csv and run nothing")
    args = p.parse_args()
    if args.summary:
        if not _read_rows(args.csv):
            p.error(f"{args.csv}: no rows to summarize")
        print(summary(_read_rows(args.csv), args.every))
        return
    for name in ("steps", "every", "window"):
        if getattr(args, name) < 1:
            p.error(f"--{name} must be >= 1, got {getattr(args, name)}")
    if args.csv.exists() and _read_rows(args.csv) and list(_read_rows(args.csv)[0]) != FIELDS:
        p.error(f"{args.csv} has other columns than {FIELDS}; pass another --csv")
    state_dir = args.state_dir or args.csv.with_name(args.csv.stem + ".state")
    args.csv.parent.mkdir(parents=True, exist_ok=True)
    th.set_num_threads(1)  # collect.py's count: the runs are the seeds' on any machine
    for seed in args.seeds:
        for update in args.updates:
            run_one(args.env, update, seed, args.steps, args.every, args.window, args.csv, state_dir)


if __name__ == "__main__":
    main()
