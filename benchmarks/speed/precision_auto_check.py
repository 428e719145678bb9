"""What ``precision="auto"`` picks on this machine, and why: one 7-member MR-exp fit (5 epochs, 500 pairs of 25
steps on point-reach) in fp32 and in bf16, timed in the same run.

    python benchmarks/speed/precision_auto_check.py [--repeats 1]

On a CPU with AMX / AVX-512 BF16, bf16 is the faster one and ``auto`` picks it; on a CPU without them, PyTorch
emulates bf16 matmuls and ``auto`` picks fp32 (docs/precision.md). The fits are timed in interleaved blocks; the
rows go to ``benchmarks/results/speed/precision_auto_check.csv``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

from sb3_pref import RewardEnsemble, ScriptedTeacher
from sb3_pref.envs.point import make_point_dataset
from sb3_pref.precision import fast_bf16, resolve_precision

sys.path.insert(0, str(Path(__file__).resolve().parent))
from harness import Recorder, add_arguments, run_blocks


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=1, help="interleaved timed blocks of each precision")
    add_arguments(parser)
    args = parser.parse_args(argv)
    ds = make_point_dataset(200, seed=0)
    prefs = ScriptedTeacher(segment_length=25).sample(ds, 500, 25, seed=0)
    rec = Recorder.from_args("precision_auto_check", args, {"members": 7, "epochs": 5, "pairs": 500})
    print(f"{rec.header()}, {torch.get_num_threads()} torch threads")

    def fit(precision: str):
        return lambda: RewardEnsemble(kind="exp", n_members=7, n_epochs=5, precision=precision, random_state=0).fit(
            prefs) and None  # fmt: skip

    rec.extend(run_blocks({"fp32": fit("fp32"), "bf16": fit("bf16")}, blocks=args.repeats))
    print(rec.table(baseline="fp32"))
    device = torch.device("cpu")
    print(f"fast_bf16: {fast_bf16(device)}; auto -> {resolve_precision('auto', device)}")
    rec.write()
    return 0


if __name__ == "__main__":
    sys.exit(main())
