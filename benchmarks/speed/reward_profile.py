"""Where a reward-ensemble epoch spends its time: matmuls against everything else, from the torch profiler.

A hand-fused reward-model update (as IQL has) could only remove the work that is not a matmul, so
``total / matmul`` is the most such an update could gain. MetaWorld sizes as in precision_speed.py (obs 39,
act 4, 25-step segments, batches of 32 pairs). The fit profiled is ``--epochs`` epochs after a 1-epoch warm-up fit.

    python benchmarks/speed/reward_profile.py [--threads 1] [--members 3] [--kind linear] [--pairs 2000] [--epochs 2]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch as th
from torch.profiler import ProfilerActivity, profile

sys.path.insert(0, str(Path(__file__).resolve().parent))
from precision_speed import synthetic_dataset

from sb3_pref import RewardEnsemble, ScriptedTeacher

MATMULS = frozenset({"aten::bmm", "aten::baddbmm", "aten::mm", "aten::addmm", "aten::matmul"})
SEGMENT = 25


def op_seconds(model: RewardEnsemble, prefs) -> dict[str, float]:
    """Self CPU seconds of every aten op during ``model.fit(prefs)``."""
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        model.fit(prefs)
    return {e.key: e.self_cpu_time_total / 1e6 for e in prof.key_averages() if e.key.startswith("aten::")}


def shares(seconds: dict[str, float]) -> dict[str, float]:
    """Matmul seconds, other seconds, the matmul share and the bound ``total / matmul``."""
    matmul = sum(v for k, v in seconds.items() if k in MATMULS)
    total = sum(seconds.values())
    if matmul <= 0:
        raise ValueError("the profile holds no matmul: nothing was trained")
    return {"matmul_s": matmul, "other_s": total - matmul, "matmul_share": matmul / total, "fused_bound": total / matmul}


def main(argv: list[str] | None = None) -> dict[str, float]:
    parser = argparse.ArgumentParser(prog="reward_profile.py", description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=1, help="torch threads (the grid runs one per run)")
    parser.add_argument("--members", type=int, default=3)
    parser.add_argument("--kind", choices=("linear", "exp"), default="linear")
    parser.add_argument("--pairs", type=int, default=2000)
    parser.add_argument("--epochs", type=int, default=2)
    parser.add_argument("--precision", choices=("bf16", "fp32", "auto"), default="auto")
    args = parser.parse_args(argv)
    for name in ("threads", "members", "pairs", "epochs"):
        if getattr(args, name) < 1:
            parser.error(f"--{name} must be at least 1, got {getattr(args, name)}")
    th.set_num_threads(args.threads)
    ds = synthetic_dataset()
    prefs = ScriptedTeacher(segment_length=SEGMENT).sample(ds, n_pairs=args.pairs, segment_length=SEGMENT, seed=0)

    def model(epochs: int) -> RewardEnsemble:
        return RewardEnsemble(
            kind=args.kind, n_members=args.members, n_epochs=epochs, random_state=0, precision=args.precision
        )

    model(1).fit(prefs)  # warm-up: first-call allocations are not what we profile
    fitted = model(args.epochs)
    seconds = op_seconds(fitted, prefs)
    out = shares(seconds)
    top = sorted(seconds.items(), key=lambda kv: -kv[1])[:8]
    print(f"{args.members} x MR-{args.kind}, {args.pairs} pairs, {args.epochs} epochs, {args.threads} thread(s), "
          f"{fitted.precision_}")  # fmt: skip
    for name, secs in top:
        print(f"  {name:28s} {secs:8.3f} s  {secs / (out['matmul_s'] + out['other_s']):6.1%}")
    print(f"matmuls {out['matmul_s']:.3f} s, everything else {out['other_s']:.3f} s: matmul share "
          f"{out['matmul_share']:.1%}; a fused update could gain at most {out['fused_bound']:.2f}x")  # fmt: skip
    return out


if __name__ == "__main__":
    main()
