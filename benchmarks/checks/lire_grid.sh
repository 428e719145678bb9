#!/usr/bin/env bash
# The LiRE-style grid (docs/benchmark.md, "The LiRE-style grid") on the buffers in DIR (<task>.npz, made by
# lire_buffers.sh), runs in OUT, one torch thread a run at nice 19. Each finished run is published into
# docs/benchmark/lire_grid and committed, one commit a run (publish_runs.py, in the background). On a fresh
# machine the published runs are restored first, so the grid continues where it stopped. Tasks: those with a
# buffer in DIR. Seeds: SEEDS, default 0 1 2 (the issue's first cut).
# --pair-set K (K >= 1): the label-draw check instead: pair set K (feedback.seed K) for MR-linear and CUDA on
# button-press-topdown and sweep-into, published into docs/benchmark/lire_pairs_K.
# --jobs N: N runs at a time (default 1), each on one thread: 2 on 2 cores once no collection runs beside it.
# --follow: for a grid started beside lire_buffers.sh on the same DIR: waits for the first buffer; while a collection
# runs, goes one seed at a time and looks for new buffers between seeds (a landed task joins from the first seed
# on); ends once no collection holds a DIR/<task>.lock and every buffer's runs are done.
#   bash benchmarks/checks/lire_grid.sh [--pair-set K] [--jobs N] [--follow] DIR OUT [SEED ...]
set -euo pipefail
pair_set=0
jobs=1
follow=0
while [[ ${1:-} == --pair-set || ${1:-} == --jobs || ${1:-} == --follow ]]; do
    flag=$1
    if [[ $flag == --follow ]]; then
        follow=1
        shift
        continue
    fi
    value=${2:-}
    shift 2 || shift
    if [[ $flag == --pair-set ]]; then
        pair_set=$value
        if ! [[ $pair_set =~ ^[1-9][0-9]*$ ]]; then
            echo "lire_grid.sh: error: --pair-set takes a positive integer (0 is the grid's own pair set), got '$pair_set'" >&2
            exit 2
        fi
    else
        jobs=$value
        if ! [[ $jobs =~ ^[1-9][0-9]*$ ]]; then
            echo "lire_grid.sh: error: --jobs takes a positive integer, got '$jobs'" >&2
            exit 2
        fi
    fi
done
if (( $# < 2 )); then
    echo "usage: bash benchmarks/checks/lire_grid.sh [--pair-set K] [--jobs N] [--follow] DIR OUT [SEED ...]" >&2
    exit 2
fi
dir=$1
out=$2
shift 2
seeds=("$@")
(( ${#seeds[@]} )) || seeds=(0 1 2)
cd "$(dirname "$0")/../.."
scan() {  # the tasks with a finished buffer in DIR, into envs
    envs=()
    local buffer task
    for buffer in "$dir"/*.npz; do
        task=$(basename "$buffer" .npz)
        if [[ -f $buffer && $buffer != *.run.npz ]] && { (( pair_set == 0 )) || [[ $task == button-press-topdown || $task == sweep-into ]]; }; then
            envs+=("$task")
        fi
    done
}
collecting() {  # whether lire_buffers.sh still collects into DIR (its DIR/lire_buffers.lock or a task's lock is held)
    local lock
    for lock in "$dir"/*.lock; do
        if [[ -f $lock ]] && ! flock -n "$lock" true; then
            return 0
        fi
    done
    return 1
}
poll=${LIRE_GRID_POLL:-300}  # seconds between two looks at DIR while following
scan
first=1  # started with lire_buffers.sh, the grid may look before the collection holds its locks: look once more
while (( follow && ${#envs[@]} == 0 )) && { collecting || (( first )); }; do
    first=0
    sleep "$poll"
    scan
done
if (( ${#envs[@]} == 0 )); then
    left=""
    (( follow )) && left=", and no collection is left (no $dir/<task>.lock held)"
    if (( pair_set > 0 )); then
        echo "lire_grid.sh: error: $dir holds no buffer of button-press-topdown or sweep-into (<task>.npz)$left" >&2
    else
        echo "lire_grid.sh: error: $dir holds no buffer (<task>.npz)$left" >&2
    fi
    exit 2
fi
. benchmarks/checks/yield.sh  # its own session (setsid) yields the cores; a terminal's is left alone
. benchmarks/checks/pins.sh  # one thread; the fp32 code paths pinned to AVX2 on every CPU kind
published=docs/benchmark/lire_grid
methods=(gt mr-linear confidence cuda)
params=()
if (( pair_set > 0 )); then
    published=docs/benchmark/lire_pairs_$pair_set
    methods=(mr-linear cuda)  # GT uses no labels: its rows are the grid's for every pair set
    params=(-params "feedback.seed:$pair_set")
fi
if [[ -d $published/runs && ! -d $out/runs ]]; then
    python benchmarks/checks/publish_runs.py restore --from $published --out "$out"
fi
mkdir -p "$out"
nice -n 19 python benchmarks/checks/publish_runs.py publish --out "$out" --to $published --git-commit --watch 120 \
    > "$out/publish.log" 2>&1 &
publisher=$!
trap 'kill $publisher 2>/dev/null || true' EXIT
grid() {  # the grid's runs on the buffers in envs, for the seeds given
    nice -n 19 python zoo/benchmark.py --envs "${envs[@]}" --methods "${methods[@]}" --seeds "$@" \
        --n-jobs "$jobs" --threads 1 --dataset-dir "$dir" --out "$out" --train-args -conf iql_lire_grid "${params[@]}"
}
ran=0  # how many buffers the last pass covered
while true; do
    if (( ${#envs[@]} > ran )); then
        ran=${#envs[@]}
        if (( follow )) && collecting; then
            # buffers may land during the pass: a seed at a time, looking between seeds, and on a landing back to
            # the first seed, so that the new task's runs also go seed-major (finished runs are skipped)
            for seed in "${seeds[@]}"; do
                grid "$seed"
                scan
                (( ${#envs[@]} > ran )) && break
            done
        else
            grid "${seeds[@]}"
        fi
    fi
    (( follow )) || break
    scan
    (( ${#envs[@]} > ran )) && continue
    collecting || break  # no collection left, and no buffer landed since the last pass
    sleep "$poll"
    scan
done
python benchmarks/checks/publish_runs.py publish --out "$out" --to $published --git-commit  # the last runs
