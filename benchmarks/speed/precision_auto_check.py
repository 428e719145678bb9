"""What ``precision="auto"`` picks on this machine, and why: one 7-member MR-exp fit (5 epochs, 500 pairs of 25
steps on point-reach) in fp32 and in bf16, timed in the same run.

    python benchmarks/precision_auto_check.py

On a CPU with AMX / AVX-512 BF16, bf16 is the faster one and ``auto`` picks it; on a CPU without them, PyTorch
emulates bf16 matmuls and ``auto`` picks fp32 (docs/precision.md).
"""

from __future__ import annotations

import time

import torch

from sb3_pref import RewardEnsemble, ScriptedTeacher
from sb3_pref.envs.point import make_point_dataset
from sb3_pref.precision import fast_bf16, resolve_precision


def main() -> None:
    ds = make_point_dataset(200, seed=0)
    prefs = ScriptedTeacher(segment_length=25).sample(ds, 500, 25, seed=0)
    flags = [f for f in ("amx_bf16", "avx512_bf16") if f in open("/proc/cpuinfo").read()]
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, cpu flags {flags or 'none of amx_bf16/avx512_bf16'}")
    seconds = {}
    for precision in ("fp32", "bf16"):
        t0 = time.perf_counter()
        RewardEnsemble(kind="exp", n_members=7, n_epochs=5, precision=precision, random_state=0).fit(prefs)
        seconds[precision] = time.perf_counter() - t0
        print(f"{precision}: {seconds[precision]:.2f} s")
    device = torch.device("cpu")
    print(f"bf16 / fp32 time: {seconds['bf16'] / seconds['fp32']:.2f}; fast_bf16: {fast_bf16(device)}; "
          f"auto -> {resolve_precision('auto', device)}")


if __name__ == "__main__":
    main()
