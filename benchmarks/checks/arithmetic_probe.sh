#!/usr/bin/env bash
# Does a pin set give a SAC collection the same bytes on every CPU kind? A short collection (button-press-topdown,
# SB3 SAC's defaults with the fused update, 2,500 steps, seed 0, one torch thread: MuJoCo, MetaWorld's reward,
# SAC's matmuls, Adam and the elementwise kernels) under each named pin set; its fingerprint, the CPU and the
# seconds go to benchmarks/results/arithmetic_probe.csv ($ARITHMETIC_PROBE_CSV). The same fingerprint on two CPU kinds under one pin set
# says that set makes the collections portable between them (minutes, where a buffer takes hours).
#
#   bash benchmarks/checks/arithmetic_probe.sh [--steps N] [SET ...]      # SET: none, avx2, compatible (default all)
#
#   none        no pins: each library picks its code path by CPU
#   avx2        benchmarks/checks/pins.sh (MKL_CBWR=AVX2, torch's and oneDNN's kernels and numpy at AVX2)
#   compatible  the same, with MKL_CBWR=COMPATIBLE: MKL's SSE2 branch, which MKL also honours on non-Intel CPUs
#               (on them MKL_CBWR=AVX2 falls back to its AUTO branch)
set -euo pipefail
cd "$(dirname "$0")/../.."
steps=2500
if [[ ${1:-} == --steps ]]; then
    steps=${2:-}
    if ! [[ $steps =~ ^[1-9][0-9]*$ ]]; then
        echo "arithmetic_probe.sh: error: --steps takes a positive integer, got '$steps'" >&2
        exit 2
    fi
    shift 2
fi
sets=("$@")
(( ${#sets[@]} )) || sets=(none avx2 compatible)
for set in "${sets[@]}"; do
    case $set in
        none|avx2|compatible) ;;
        *) echo "arithmetic_probe.sh: error: unknown pin set '$set' (none, avx2, compatible)" >&2; exit 2 ;;
    esac
done
csv=${ARITHMETIC_PROBE_CSV:-benchmarks/results/arithmetic_probe.csv}
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
i=0
for set in "${sets[@]}"; do
    i=$((i + 1))
    (
        export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 MUJOCO_GL=${MUJOCO_GL:-osmesa}
        if [[ $set != none ]]; then
            . benchmarks/checks/pins.sh
        fi
        [[ $set == compatible ]] && export MKL_CBWR=COMPATIBLE
        start=$(date +%s.%N)
        sb3-pref collect --env button-press-topdown --source sac --steps "$steps" --seed 0 --no-progress \
            --out "$tmp/$i.npz" > "$tmp/$i.log" 2>&1 || { tail -5 "$tmp/$i.log" >&2; exit 1; }
        seconds=$(python -c "import sys; print(f'{float(sys.argv[2]) - float(sys.argv[1]):.1f}')" "$start" "$(date +%s.%N)")
        python - "$tmp/$i.npz" "$set" "$steps" "$seconds" "$csv" <<'EOF'
import csv, sys
from pathlib import Path

from sb3_pref import OfflineDataset
from sb3_pref.precision import arithmetic, cpu_vendor
from sb3_pref.utils import atomic_path

sys.path.insert(0, str(Path("benchmarks/speed").resolve()))
import harness  # noqa: E402  (the speed harness's machine description)

npz, pin_set, steps, seconds, out = sys.argv[1:]
info = harness.machine_info()
vendor = cpu_vendor()
row = {"cpu": info["cpu_model"], "vendor": vendor, "cpu_flags": info["cpu_flags"], "torch_version": info["torch_version"],
       "pin_set": pin_set,
       "arithmetic": " ".join(f"{k}={v}" for k, v in arithmetic().items() if k != "cpu_vendor"),
       "env": "button-press-topdown", "steps": steps, "seed": "0",
       "fingerprint": OfflineDataset.load(npz).fingerprint(), "seconds": seconds}
path = Path(out)
rows = list(csv.DictReader(path.open())) if path.is_file() else []
with atomic_path(path) as tmp, open(tmp, "w", newline="") as f:
    w = csv.DictWriter(f, fieldnames=list(row))
    w.writeheader()
    w.writerows([*rows, row])
same = sorted({r["cpu"] + " (" + r["vendor"] + ")" for r in rows
               if r["pin_set"] == pin_set and r["steps"] == steps and r["fingerprint"] == row["fingerprint"]
               and r["vendor"] + r["cpu_flags"] != vendor + info["cpu_flags"]})
others = sorted({r["cpu"] + " (" + r["vendor"] + ")" for r in rows
                 if r["pin_set"] == pin_set and r["steps"] == steps and r["fingerprint"] != row["fingerprint"]})
print(f"{pin_set:>10}: {row['fingerprint']} in {seconds} s ({row['arithmetic']})"
      + (f"; the same on {', '.join(same)}" if same else "")
      + (f"; DIFFERENT on {', '.join(others)}" if others else ""))
EOF
    )
done
