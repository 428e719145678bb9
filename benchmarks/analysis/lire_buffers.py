"""The LiRE-style buffers' record: one row per buffer (its dataset card's ``lire`` block) in
``benchmarks/results/lire_buffers.csv``, beside LiRE's figures, and a check of a regenerated buffer's fingerprint.

    python benchmarks/analysis/lire_buffers.py record /work/lire_runs/button-press-topdown-lire-s0.npz \\
        --seconds 2700 --machine "AMD EPYC (AVX2), load 6"
    python benchmarks/analysis/lire_buffers.py check /path/to/regenerated.npz   # against the committed fingerprint
    python benchmarks/analysis/lire_buffers.py check OUT.run.ckpt   # a regeneration still running: the cuts it has passed
    python benchmarks/analysis/lire_buffers.py table    # docs/benchmark.md's table of the buffers
    python benchmarks/analysis/lire_buffers.py plot docs/figures/lire_buffers.png   # their return histograms
    python benchmarks/analysis/lire_buffers.py progress BUFFER.npz   # reach, move, succeed: per 20 episodes
    python benchmarks/analysis/lire_buffers.py progress OUT.run.ckpt # the same for a collection still running
    python benchmarks/analysis/lire_buffers.py values OUT.run.ckpt --env box-close  # its critics against its returns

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
from sb3_pref.data.collect import checkpoint
from sb3_pref.data.collect.cache import card_path
from sb3_pref.data.collect.lire import LIRE_Q, LIRE_RUNS, LIRE_UNIT, prefix
from sb3_pref.envs.make import canonical_name
from sb3_pref.precision import cpu_vendor
from sb3_pref.utils import DataError, atomic_path

CSV = Path(__file__).resolve().parents[2] / "benchmarks" / "results" / "lire_buffers.csv"
COLUMNS = ["env", "seed", "runs", "q", "cut", "transitions", "episodes", "success_fraction", "success_50_step",
           "return_hist_counts", "return_hist_edges", "fingerprint", "cut50_episodes", "cut50_success_fraction",
           "cut50_fingerprint", "collect_seconds", "machine",
           "lire_transitions", "lire_success_fraction", "sac", "success_window", "arithmetic"]  # fmt: skip
# SAC's settings the card records and the row keeps (buffer_size and device change nothing in the data)
SAC_KEYS_LEFT_OUT = ("buffer_size", "device")
LIRE_SUCCESS = {"box-close": 0.08}  # "only ~8 % of episodes reach success at any step"


def _rows(npz: Path, seconds: float | None, machine: str) -> list[dict[str, str]]:
    """The buffer's row; for a success50 buffer whose SAC ran past q x 100k, also the q cut's row (from the card's
    ``q_cut``: the same run's first q x 100k transitions)."""
    card_file = card_path(npz)
    if not card_file.is_file():
        raise DataError("no dataset card beside the buffer", card_file)
    card = json.loads(card_file.read_text())
    lire = card.get("lire")
    if not isinstance(lire, dict):
        raise DataError("the card has no 'lire' block (not made by sb3-pref collect --lire)", card_file)
    env = card["env"]
    cut = lire.get("cut_at", "q")
    # the protocol's other cut, for a q buffer: the buffer up to its SAC's 50 % point (the episodes ending there)
    cut50 = {"cut50_episodes": "", "cut50_success_fraction": "", "cut50_fingerprint": ""}
    if cut == "q" and lire["success_50_step"] is not None:
        data = OfflineDataset.load(npz)
        part = prefix(data, lire["success_50_step"])
        cut50 = {"cut50_episodes": str(part.n_episodes), "cut50_success_fraction": f"{part.episode_successes.mean():.4f}",
                 "cut50_fingerprint": part.fingerprint()}  # fmt: skip
    sac = {k: v for k, v in sorted(((card.get("params") or {}).get("sac") or {}).items()) if k not in SAC_KEYS_LEFT_OUT}
    common = {
        "env": env, "seed": str(card["seed"]), "runs": str(lire["runs"]), "q": f"{lire['q']:g}",
        "sac": _cell(sac),
        "arithmetic": _cell((card.get("params") or {}).get("arithmetic")),
        # the episodes the 50 % point is read over (10: before it was recorded)
        "success_window": str(lire.get("success_window", 10)),
        "lire_transitions": str(int(LIRE_Q[env] * LIRE_UNIT * LIRE_RUNS)),
        "lire_success_fraction": "" if env not in LIRE_SUCCESS else f"{LIRE_SUCCESS[env]:.2f}",
    }  # fmt: skip
    row = {
        **common, "cut": cut, **_figures(lire), **cut50,
        "success_50_step": "" if lire["success_50_step"] is None else str(lire["success_50_step"]),
        "collect_seconds": "" if seconds is None else f"{seconds:.0f}", "machine": machine,
    }  # fmt: skip
    rows = [row]
    if cut == "success50" and "q_cut" in lire and "derived_from" not in lire:
        ran_past = lire["transitions"] > lire["q_cut"]["transitions"]  # the 50 % point lies beyond q x 100k
        # within q x 100k, the q buffer's own 50 % cut is this buffer; past it, the q buffer has none (empty columns)
        own = cut50 if ran_past else {"cut50_episodes": str(lire["episodes"]),
                                      "cut50_success_fraction": f"{lire['success_fraction']:.4f}",
                                      "cut50_fingerprint": lire["fingerprint"]}  # fmt: skip
        rows.append({**common, "cut": "q", **_figures(lire["q_cut"]), **own,
                     "success_50_step": "" if ran_past else str(lire["success_50_step"] or ""), "collect_seconds": "",
                     "machine": f"{machine}; the first q x 100k transitions of the success50 run"})  # fmt: skip
    return rows


def _cell(block: dict | None) -> str:
    """A card's settings as one CSV cell, ``key=value`` pairs ('' for none: e.g. a card from before the CPU code
    paths were recorded)."""
    return "" if not block else " ".join(f"{k}={v}" for k, v in block.items())


def _figures(block: dict) -> dict[str, str]:
    hist = block["return_histogram"]
    return {
        "transitions": str(block["transitions"]), "episodes": str(block["episodes"]),
        "success_fraction": f"{block['success_fraction']:.4f}",
        "return_hist_counts": " ".join(map(str, hist["counts"])),
        "return_hist_edges": " ".join(f"{e:.1f}" for e in hist["edges"]), "fingerprint": block["fingerprint"],
    }  # fmt: skip


def _key(r: dict[str, str]) -> tuple[str, int, int, str]:
    return r["env"], int(r["seed"]), int(r["runs"]), r.get("cut") or "q"


def table(rows: list[dict[str, str]], seed: str = "0") -> str:
    """One line per LiRE task (seed ``seed``, one run): both cuts beside LiRE's figures; '-': not made yet."""
    out = ["| task | q | q cut: transitions (1 run) | LiRE (3 runs) | q cut: success | LiRE | our 50 % point "
           "(step) | own-50 % cut: transitions, success | fingerprint: q cut / own cut |", "|---" * 9 + "|"]
    for env in LIRE_Q:
        mine = {r.get("cut") or "q": r for r in rows if r["env"] == env and r["seed"] == seed and r["runs"] == "1"}
        q, s50 = mine.get("q"), mine.get("success50")
        lire_n = f"{int(LIRE_Q[env] * LIRE_UNIT * LIRE_RUNS):,}"
        lire_s = f"~{LIRE_SUCCESS[env]:.2f}" if env in LIRE_SUCCESS else "n/a"
        if s50 is not None:
            reached = s50["success_50_step"] != ""
            point = f"{int(s50['success_50_step']):,}" if reached else f"not by {int(s50['transitions']):,}"
            own = f"{int(s50['transitions']):,}, {float(s50['success_fraction']):.3f}" + ("" if reached else " (capped)")
            own_fp = s50["fingerprint"]
        elif q is not None and q["cut50_fingerprint"]:
            point = f"{int(q['success_50_step']):,}"
            own = f"{int(q['success_50_step']):,}, {float(q['cut50_success_fraction']):.3f}"
            own_fp = q["cut50_fingerprint"]
        else:
            point = "-" if q is None else f"not by {int(q['transitions']):,}"
            own, own_fp = "-", "-"
        q_n = "-" if q is None else f"{int(q['transitions']):,}"
        q_s = "-" if q is None else f"{float(q['success_fraction']):.3f}"
        q_fp = "-" if q is None else f"`{q['fingerprint']}`"
        own_fp = own_fp if own_fp == "-" else f"`{own_fp}`"
        out.append(f"| {env} | {LIRE_Q[env]:g} | {q_n} | {lire_n} | {q_s} | {lire_s} | {point} | {own} | {q_fp} / {own_fp} |")
    return "\n".join(out)


def plot(rows: list[dict[str, str]], path: Path, csv_path: Path = CSV, seed: str = "0") -> list[str]:
    """Each made buffer's episode-return histogram (the CSV's counts and edges), its q cut and its own cut in one
    panel per task, titled with their success shares; returns the tasks drawn."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cuts: dict[str, dict[str, dict[str, str]]] = {}
    for r in rows:
        if r["seed"] == seed and r["runs"] == "1":
            cuts.setdefault(r["env"], {})[r.get("cut") or "q"] = r
    envs = [e for e in LIRE_Q if e in cuts]
    if not envs:
        raise DataError(f"no buffer of seed {seed} in the CSV to plot", csv_path)
    cols = min(4, len(envs))
    n_rows = -(-len(envs) // cols)
    fig, axes = plt.subplots(n_rows, cols, figsize=(3.4 * cols, 2.6 * n_rows), squeeze=False)
    for ax in axes.flat[len(envs):]:
        ax.set_visible(False)
    styles = {"q": ("tab:gray", "q cut"), "success50": ("tab:red", "own-50 % cut")}
    for ax, env in zip(axes.flat, envs, strict=False):  # the grid may hold more panels than tasks
        title = []
        for cut, (color, label) in styles.items():
            r = cuts[env].get(cut)
            if r is None:
                continue
            counts = np.array(r["return_hist_counts"].split(), dtype=float)
            edges = np.array(r["return_hist_edges"].split(), dtype=float)
            ax.stairs(counts, edges, color=color, label=f"{label}: {int(r['episodes'])} episodes", lw=1.6)
            title.append(f"{float(r['success_fraction']):.3f} ({'q' if cut == 'q' else 'own'})")
        ax.set_title(f"{env}\nsuccessful episodes: {', '.join(title)}", fontsize=9)
        ax.set_xlabel("episode return (GT)", fontsize=8)
        ax.set_ylabel("episodes", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.legend(fontsize=7)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=100, format="png")
    plt.close(fig)
    return envs


def progress(data: OfflineDataset, block: int = 20) -> str:
    """Per block of ``block`` episodes of a MetaWorld buffer (observation: hand position ``[0:3]``, the object's
    ``[4:7]``, the goal's ``[36:39]``): the median over its episodes of the closest hand-object and object-goal
    distances, the median return and the success share. Where SAC has learnt to reach but not to move the object,
    the hand-object distance falls and the object-goal distance stays."""
    if data.obs_dim != 39:
        raise DataError(f"expected MetaWorld's 39-dim observations, got {data.obs_dim}", field="observations")
    if block < 1:
        raise DataError(f"must be a positive integer, got {block}", field="block")
    obs, bounds = data.observations, data.episode_starts
    hand = np.linalg.norm(obs[:, 0:3] - obs[:, 4:7], axis=1)
    goal = np.linalg.norm(obs[:, 4:7] - obs[:, 36:39], axis=1)
    starts = bounds[:-1]
    hand_min, goal_min = np.minimum.reduceat(hand, starts), np.minimum.reduceat(goal, starts)
    returns, success = data.episode_returns, data.episode_successes
    lines = ["| episodes | closest hand-object (m), median | closest object-goal (m), median | return, median | "
             "success |", "|---|---|---|---|---|"]  # fmt: skip
    for a in range(0, data.n_episodes, block):
        b = min(a + block, data.n_episodes)
        lines.append(f"| {a + 1}-{b} | {np.median(hand_min[a:b]):.3f} | {np.median(goal_min[a:b]):.3f} | "
                     f"{np.median(returns[a:b]):.0f} | {success[a:b].mean():.2f} |")
    return "\n".join(lines)


def critic_values(folder: Path, task: str, n_blocks: int = 3, block: int = 20, every: int = 50) -> str:
    """SAC's critics against what happened, at a collection's latest checkpoint: per block of ``block`` episodes
    (the first, the middle and the last of ``n_blocks``), the mean of min(Q1, Q2)(s, a) over every ``every``-th
    step and the mean discounted return-to-go from those steps (gamma 0.99, to the episode's end). A critic whose
    values run far above the returns has diverged; the policy it trains then loses return."""
    import torch
    from stable_baselines3 import SAC

    from sb3_pref.envs.make import make_env

    pointer = checkpoint.read_pointer(folder)
    if pointer is None:
        raise DataError(f"no checkpoint ({checkpoint.LATEST} missing)", folder)
    sac = dict(pointer["settings"].get("sac") or {})
    if not isinstance(sac.get("policy_kwargs", {}), dict):  # kept as its repr when it held more than JSON holds
        raise DataError("the run's policy_kwargs cannot be rebuilt from the checkpoint's settings", folder)
    step, episodes, ent = checkpoint.peek(folder)
    if len(episodes) < block:
        raise DataError(f"{len(episodes)} finished episodes at step {step}, fewer than a block of {block}", folder)
    gamma = float(sac.get("gamma", 0.99))
    kept = {k: v for k, v in sac.items() if k not in ("buffer_size", "device", "learning_starts")}
    model = SAC("MlpPolicy", make_env(task), buffer_size=1, device="cpu", **kept)
    weights = torch.load(pointer["path"] / "weights.pt", weights_only=True)
    model.set_parameters(weights["params"], exact_match=False)
    starts = np.unique(np.linspace(0, len(episodes) - block, n_blocks).round().astype(int))
    lines = [f"checkpoint at step {step:,}" + ("" if ent is None else f"; SAC's entropy coefficient {ent:.4g}"),
             "| episodes | min(Q1, Q2), mean | discounted return-to-go, mean | mean abs(action) |", "|---|---|---|---|"]
    for a in starts:
        q, g, act = [], [], []
        for ep in episodes[a : a + block]:
            r = ep["rewards"].astype(np.float64)
            to_go = np.zeros_like(r)
            acc = 0.0
            for i in range(len(r) - 1, -1, -1):
                acc = r[i] + gamma * acc
                to_go[i] = acc
            obs = torch.as_tensor(ep["observations"][::every], dtype=torch.float32)
            actions = torch.as_tensor(ep["actions"][::every], dtype=torch.float32)
            with torch.no_grad():
                q.append(torch.min(*model.critic(obs, actions)).numpy().ravel())
            g.append(to_go[::every])
            act.append(np.abs(ep["actions"]).mean())
        lines.append(f"| {a + 1}-{a + block} | {np.concatenate(q).mean():.1f} | {np.concatenate(g).mean():.1f} | "
                     f"{np.mean(act):.2f} |")
    return "\n".join(lines)


def _row_vendor(row: dict[str, str]) -> str:
    """The CPU vendor a committed row was made on: its arithmetic's ``cpu_vendor``, or for a row from before that
    was recorded, read off its machine column."""
    for word in row.get("arithmetic", "").split():
        if word.startswith("cpu_vendor="):
            return word.split("=", 1)[1]
    machine = row.get("machine", "")
    return "AuthenticAMD" if "AMD" in machine else "GenuineIntel" if ("Intel" in machine or "Xeon" in machine) else ""


def _arithmetic_hint(row: dict[str, str], arithmetic: dict | None, what: str) -> None:
    """After a fingerprint differs: name both CPU code paths when they differ, the likely reason."""
    mine = _cell(arithmetic)
    theirs, here = _row_vendor(row), (arithmetic or {}).get("cpu_vendor") or cpu_vendor()
    if theirs and here and theirs != here:
        print(f"  the CPU vendors differ (the committed row's: {theirs}; this {what}'s: {here}): MKL takes its "
              "MKL_CBWR=AVX2 branch on Intel CPUs only (its AUTO branch elsewhere), so the pinned bytes differ "
              "between vendors (docs/analysis/cross-cpu-bytes.md)")  # fmt: skip
    elif row.get("arithmetic", "") != mine:
        print(f"  the committed row's arithmetic: {row.get('arithmetic') or 'not recorded'}; this {what}'s: "
              f"{mine or 'not recorded'} (source benchmarks/checks/pins.sh before collecting)")


def check_running(folder: Path, rows: list[dict[str, str]], csv_path: Path) -> int:
    """A regeneration still running, read at its latest checkpoint: the committed rows of its task and seed whose
    transitions its finished episodes already cover (the q cut at q x 100k, the own cut at its 50 % point) are
    compared with the same prefix of the run. 0: every cut passed so far matches; 1: one differs."""
    info = checkpoint.read_pointer(folder)
    if info is None:
        raise DataError(f"no checkpoint ({checkpoint.LATEST} missing)", folder)
    env, seed = canonical_name(str(info["settings"]["env"])), str(info["settings"]["seed"])
    want = sorted((r for r in rows if r["env"] == env and r["seed"] == seed and r["runs"] == "1"),
                  key=lambda r: int(r["transitions"]))  # fmt: skip
    if not want:
        raise DataError(f"no committed row for {env} seed {seed}", csv_path)
    step, episodes, _ = checkpoint.peek(folder)
    run = OfflineDataset.from_episodes(episodes) if episodes else None
    status = 0
    for r in want:
        n = int(r["transitions"])
        name = f"{env} seed {seed}, {'q' if r['cut'] == 'q' else 'own-50 %'} cut ({n:,} transitions)"
        if run is None or len(run) < n:
            print(f"{name}: not reached yet (checkpoint at step {step:,})")
            continue
        got = prefix(run, n).fingerprint()
        same = got == r["fingerprint"]
        print(f"{name}: fingerprint {got} {'matches' if same else 'DIFFERS from ' + r['fingerprint']}")
        if not same:
            _arithmetic_hint(r, info["settings"].get("arithmetic"), "run")
        status = status or (0 if same else 1)
    return status


def _read(csv_path: Path | None = None) -> list[dict[str, str]]:
    csv_path = CSV if csv_path is None else csv_path
    if not csv_path.is_file():
        return []
    with open(csv_path, newline="") as f:
        return list(csv.DictReader(f))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--csv", type=Path, default=None, help=f"the buffers' CSV (default {CSV.relative_to(CSV.parents[2])})")
    sub = p.add_subparsers(dest="cmd", required=True)
    rec = sub.add_parser("record", help="add or replace the buffer's row (by env, seed, runs, cut)")
    rec.add_argument("npz", type=Path)
    rec.add_argument("--seconds", type=float, default=None, help="the collection's wall time, if the card has none")
    rec.add_argument("--machine", default="", help="CPU and load during the collection")
    chk = sub.add_parser("check", help="compare a regenerated buffer's fingerprint with the committed row")
    chk.add_argument("npz", type=Path, help="a regenerated buffer, or a regeneration's checkpoint folder (OUT.run.ckpt): "
                                            "the committed cuts its finished episodes have passed")  # fmt: skip
    sub.add_parser("table", help="the markdown table of docs/benchmark.md's LiRE-style buffers, from the CSV")
    plt_ = sub.add_parser("plot", help="each buffer's episode-return histogram (q cut and own cut), from the CSV")
    plt_.add_argument("png", type=Path)
    prg = sub.add_parser("progress", help="a MetaWorld buffer's SAC, per block of episodes: how near the hand gets "
                                          "to the object and the object to its goal, and the success share")  # fmt: skip
    prg.add_argument("npz", type=Path, help="a buffer, or a running collection's checkpoint folder (OUT.run.ckpt)")
    prg.add_argument("--block", type=int, default=20, help="episodes a line (20)")
    val = sub.add_parser("values", help="a running SAC collection's critics against its returns (has it diverged?)")
    val.add_argument("ckpt", type=Path, help="the collection's checkpoint folder (OUT.run.ckpt)")
    val.add_argument("--env", required=True, help="the task it collects")
    args = p.parse_args(argv)
    try:
        if args.cmd == "values":
            print(critic_values(args.ckpt, args.env))
            return 0
        if args.cmd == "table":
            print(table(_read(args.csv)))
            return 0
        if args.cmd == "plot":
            envs = plot(_read(args.csv), args.png, args.csv or CSV)
            print(f"{args.png}: {', '.join(envs)}")
            return 0
        if args.cmd == "progress":
            if not args.npz.is_dir():
                print(progress(OfflineDataset.load(args.npz), args.block))
                return 0
            step, episodes, ent = checkpoint.peek(args.npz)
            if not episodes:
                raise DataError(f"no finished episode yet at step {step}", args.npz)
            print(f"checkpoint at step {step:,}: {len(episodes)} finished episodes"
                  + ("" if ent is None else f"; SAC's entropy coefficient {ent:.4g}"))  # fmt: skip
            print(progress(OfflineDataset.from_episodes(episodes), args.block))
            return 0
        if args.cmd == "record":
            card = json.loads(card_path(args.npz).read_text()) if card_path(args.npz).is_file() else {}
            new = _rows(args.npz, args.seconds if args.seconds is not None else card.get("collect_seconds"), args.machine)
            old = {_key(r): r for r in _read(args.csv)}
            status = 0
            for i, row in enumerate(new):
                kept = old.get(_key(row))
                if i > 0 and kept is not None:  # a q row of its own (timed) stays over one read off a card
                    same = kept["fingerprint"] == row["fingerprint"]
                    print(f"{row['env']} seed {row['seed']}: the run's first q x 100k transitions "
                          f"{'match' if same else 'DIFFER from'} the recorded q buffer ({kept['fingerprint']})")
                    status = status or (0 if same else 1)
                    continue
                old[_key(row)] = row
            with atomic_path(args.csv or CSV) as tmp, open(tmp, "w", newline="") as f:
                w = csv.DictWriter(f, fieldnames=COLUMNS, restval="")
                w.writeheader()
                w.writerows({**r, "cut": r.get("cut") or "q"} for _, r in sorted(old.items()))
            for row in new:
                print(",".join(row.get(c, "") for c in COLUMNS))
            return status
        if args.npz.is_dir():
            return check_running(args.npz, _read(args.csv), args.csv or CSV)
        ds = OfflineDataset.load(args.npz)
        env, seed = ds.metadata.get("env"), str(ds.metadata.get("seed"))
        want = [r for r in _read(args.csv) if r["env"] == env and r["seed"] == seed]
        if not want:
            raise DataError(f"no committed row for {env} seed {seed}", args.csv or CSV)
        got = ds.fingerprint()
        ok = any(got in (r["fingerprint"], r["cut50_fingerprint"]) for r in want)
        print(f"{env} seed {seed}: fingerprint {got} {'matches' if ok else 'DIFFERS from ' + want[0]['fingerprint']}")
        if not ok:
            _arithmetic_hint(want[0], (ds.metadata.get("params") or {}).get("arithmetic"), "buffer")
        return 0 if ok else 1
    except (DataError, OSError, KeyError, ValueError) as exc:
        print(f"lire_buffers.py: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
