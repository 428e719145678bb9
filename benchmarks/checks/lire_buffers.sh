#!/usr/bin/env bash
# The LiRE-style grid's buffers (docs/benchmark.md, "The LiRE-style grid"), one task after another: each task's
# own-50 % cut (sb3-pref collect --lire --cut success50, seed 0) into DIR/<task>.npz, the layout zoo/benchmark.py's
# --dataset-dir reads. One torch thread at nice 19, with the session's autogroup lowered too. Resumable: after a
# kill, rerun the same command; a task continues from its last checkpoint and finished ones are skipped. Each
# finished buffer's rows go into benchmarks/results/lire_buffers.csv (commit them).
#   bash benchmarks/checks/lire_buffers.sh DIR TASK [TASK ...]
set -euo pipefail
if (( $# < 2 )); then
    echo "usage: bash benchmarks/checks/lire_buffers.sh DIR TASK [TASK ...]" >&2
    exit 2
fi
dir=$1
shift
cd "$(dirname "$0")/../.."
mkdir -p "$dir"
echo 19 > /proc/self/autogroup 2>/dev/null || true  # nice acts only within an autogroup (a terminal session)
. benchmarks/checks/pins.sh  # one thread; the fp32 code paths pinned to AVX2 on every CPU kind
machine="$(lscpu | sed -n 's/^Model name: *//p' | head -1), 1 torch thread at nice 19"
for task in "$@"; do
    out=$dir/$task.npz
    if [[ ! -f $out ]]; then
        nice -n 19 sb3-pref collect --env "$task" --lire --cut success50 --seed 0 --out "$out"
        nice -n 19 python benchmarks/analysis/lire_buffers.py record "$out" --machine "$machine"
    fi
    echo "lire_buffers.sh: $task: $out"
done
