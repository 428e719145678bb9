#!/usr/bin/env bash
# The LiRE-style grid's buffers (docs/benchmark.md, "The LiRE-style grid"): each task's own-50 % cut
# (sb3-pref collect --lire --cut success50, seed 0) into DIR/<task>.npz, the layout zoo/benchmark.py's
# --dataset-dir reads. One torch thread a task at nice 19 (started with setsid, its session's autogroup at nice 10:
# below the terminal's work, above lire_grid.sh's 19).
# --jobs N: N tasks at a time (default 1, one after another); each task is its own one-thread process, so on 2 cores
# several can share the machine (and the grid beside them) without OpenMP's threads fighting.
# Resumable: after a kill, rerun the same command; a task continues from its last checkpoint and finished ones are
# skipped. A task that another invocation is collecting (its DIR/<task>.lock held) is skipped too. Each finished
# buffer's rows go into benchmarks/results/lire_buffers.csv ($LIRE_BUFFERS_CSV), and its action record (sb3-pref
# actions export, once its fingerprint matches the CSV's) into benchmarks/results/lire_actions/<task>.npz
# ($LIRE_ACTIONS_DIR); commit both.
# A task with a committed action record is rebuilt from it (sb3-pref actions replay: its env stepped through the
# recorded actions, minutes instead of hours of SAC) and checked against the committed fingerprint;
# --collect runs SAC for it instead (a regeneration check of the seed). A task still collecting resumes from its
# packed checkpoint in benchmarks/results/lire_runs/<task>/ ($LIRE_RUNS_DIR; publish_runs.py pack writes it) when
# DIR holds no checkpoint of its own: the machine that packed it went, and this one continues.
#   bash benchmarks/checks/lire_buffers.sh [--jobs N] [--collect] DIR TASK [TASK ...]
set -euo pipefail
jobs=1
replay=1
while [[ ${1:-} == --jobs || ${1:-} == --collect ]]; do
    if [[ $1 == --collect ]]; then
        replay=0
        shift
        continue
    fi
    jobs=${2:-}
    if ! [[ $jobs =~ ^[1-9][0-9]*$ ]]; then
        echo "lire_buffers.sh: error: --jobs takes a positive integer, got '$jobs'" >&2
        exit 2
    fi
    shift 2
done
if (( $# < 2 )); then
    echo "usage: bash benchmarks/checks/lire_buffers.sh [--jobs N] [--collect] DIR TASK [TASK ...]" >&2
    exit 2
fi
dir=$1
shift
cd "$(dirname "$0")/../.."
# every task is checked before anything starts: an unknown one would otherwise fail hours in, after the others ran
python -W ignore - "$@" <<'EOF'
import sys
from sb3_pref.data.collect.lire import LIRE_Q
for task in sys.argv[1:]:
    if task not in LIRE_Q:  # the name DIR/<task>.npz takes, which the grid reads as the task
        print(f"lire_buffers.sh: error: LiRE's protocol has no task {task!r}; its tasks: {', '.join(LIRE_Q)}",
              file=sys.stderr)
        sys.exit(2)
EOF
mkdir -p "$dir"
# held (shared: invocations side by side each hold it) until the last task ends, so lire_grid.sh --follow sees the
# collection between two tasks too, when no task lock is held
exec 8> "$dir/lire_buffers.lock"
flock -s 8
. benchmarks/checks/yield.sh 10  # its own session (setsid) yields to the terminal, and the grid to it; a terminal's is left alone
. benchmarks/checks/pins.sh  # one thread; the fp32 code paths pinned to AVX2 on every CPU kind
csv=${LIRE_BUFFERS_CSV:-benchmarks/results/lire_buffers.csv}
actions=${LIRE_ACTIONS_DIR:-benchmarks/results/lire_actions}
packs=${LIRE_RUNS_DIR:-benchmarks/results/lire_runs}
capability=$(python -c "import torch; print(torch.backends.cpu.get_cpu_capability())")
flags=$(lscpu | sed -n 's/^Flags: *//p' | head -1)
isa="AVX2 only"  # the CPU kind, as the docs name it (the kinds met so far differ in these flags)
[[ " $flags " == *" avx512f "* ]] && isa="AVX-512"
[[ " $flags " == *" avx512_bf16 "* ]] && isa="AVX-512 BF16"
[[ " $flags " == *" amx_tile "* ]] && isa="AMX"
machine="$(lscpu | sed -n 's/^Model name: *//p' | head -1) with $isa (torch's fp32 paths pinned to $capability), 1 torch thread at nice 19; benchmarks/checks/pins.sh"

collect() {  # one task, under its lock
    local task=$1 out=$dir/$1.npz
    exec 9> "$dir/$task.lock"
    if ! flock -n 9; then
        echo "lire_buffers.sh: $task: another invocation is collecting it (skipped)"
        return 0
    fi
    local record=$actions/$task.npz
    if [[ ! -f $out ]] && (( replay )) && [[ -f $record ]]; then
        nice -n 19 sb3-pref actions replay "$record" --out "$out" --no-progress > "$dir/$task.log" 2>&1 \
            || { echo "lire_buffers.sh: $task: replaying $record failed:" >&2; tail -1 "$dir/$task.log" >&2; return 1; }
        python benchmarks/analysis/lire_buffers.py --csv "$csv" check "$out" || return 1
        echo "lire_buffers.sh: $task: $out (replayed from $record)"
        return 0
    fi
    if [[ ! -f $out && ! -f $dir/$task.run.npz && ! -f $dir/$task.run.ckpt/latest.json && -f $packs/$task/manifest.json ]]; then
        nice -n 19 sb3-pref actions unpack "$packs/$task" "$dir/$task.run.ckpt" \
            || { echo "lire_buffers.sh: $task: unpacking $packs/$task failed" >&2; return 1; }
    fi
    if [[ ! -f $out ]]; then
        nice -n 19 sb3-pref collect --env "$task" --lire --cut success50 --seed 0 --out "$out" > "$dir/$task.log" 2>&1 \
            || { echo "lire_buffers.sh: $task: failed (the end of $dir/$task.log):" >&2; tail -3 "$dir/$task.log" >&2; return 1; }
        # one record at a time: two tasks finishing together must not both rewrite the CSV from the same copy
        flock "$dir/record.lock" nice -n 19 python benchmarks/analysis/lire_buffers.py --csv "$csv" record "$out" --machine "$machine"
    fi
    if [[ ! -f $record ]]; then  # a buffer of other bytes than the committed row's never becomes the record
        python benchmarks/analysis/lire_buffers.py --csv "$csv" check "$out" > /dev/null \
            || { echo "lire_buffers.sh: $task: $out is not the buffer of $csv's row; no action record written" >&2; return 1; }
        mkdir -p "$actions"
        sb3-pref actions export "$out" "$record" > /dev/null
    fi
    echo "lire_buffers.sh: $task: $out"
}

status=0
running=0
for task in "$@"; do
    if (( running == jobs )); then
        wait -n || status=1
        running=$((running - 1))
    fi
    collect "$task" &
    running=$((running + 1))
done
while (( running > 0 )); do
    wait -n || status=1
    running=$((running - 1))
done
exit $status
