#!/usr/bin/env bash
# Issue 15's remaining runs, in priority order, for a session to start and leave running (docs/benchmark.md,
# "Issue 15, part 2"). Every step is resumable: a published run is skipped, a killed run continues from its last
# resume point (same machine), a dataset already collected is loaded. Run it from the repo root in the README's
# venv; each finished run is committed under docs/benchmark/<grid>/ as it completes.
# Nothing on a session's machine outlives it, so the steps that need a SAC dataset (which must be collected again on
# a fresh machine, and cannot resume mid-run elsewhere) start only when the session has time left for the whole step:
# QUEUE_DEADLINE (any `date -d` time, e.g. 23:20) says when the session ends; unset, every step runs.
#   bash benchmarks/issue15_queue.sh                        # everything left, two runs at a time
#   QUEUE_DEADLINE=23:20 bash benchmarks/issue15_queue.sh   # the same, skipping a dataset step that would not finish
#   bash benchmarks/issue15_queue.sh --dry-run              # what each step would run
set -uo pipefail
DRY=()
[ "${1:-}" = "--dry-run" ] && DRY=(--dry-run)
export MUJOCO_GL=${MUJOCO_GL:-osmesa}
LOGS=${LOGS:-logs/issue15}
LIRE_DIR=${LIRE_DIR:-${SB3_PREF_DATA:-$HOME/.cache/sb3_pref}/lire}
mkdir -p "$LOGS" "$LIRE_DIR"
TASKS=(box-close button-press-topdown button-press-topdown-wall dial-turn drawer-open lever-pull sweep sweep-into)
step() { echo "[queue] $(date -u +%H:%M:%S) $*"; }
bench() { python zoo/benchmark.py "${DRY[@]}" --git-commit --n-jobs 2 --threads 1 "$@"; }  # "$@" ends with --train-args
DEADLINE=""
if [ -n "${QUEUE_DEADLINE:-}" ]; then
    DEADLINE=$(date -d "$QUEUE_DEADLINE" +%s) || { echo "QUEUE_DEADLINE: not a time: $QUEUE_DEADLINE" >&2; exit 2; }
fi
fits() {  # fits MINUTES "what": true when the session has MINUTES left (always without QUEUE_DEADLINE)
    [ -z "$DEADLINE" ] && return 0
    local left=$(( (DEADLINE - $(date +%s)) / 60 ))
    [ "$left" -ge "$1" ] && return 0
    step "skipped for this session: $2 needs about $1 min, $left min left"
    return 1
}
pending() { python zoo/benchmark.py --dry-run "$@" | grep -c '^\[pending\]'; }  # runs not yet published

# 2. The paper's rows (GT, MR-linear, confidence, CUDA) before the MR-exp rows everywhere, since the issue cuts the
#    MR-exp rows first and seeds (down to 3) second: grid seed 0 (paper's rows), Tables 8 / 10, grid seeds 1 and 2
#    (paper's rows), the LiRE-style task (its SAC dataset and the 5 seeds' runs, when the session has time for them),
#    walker-walk (its dataset and runs, when there is time), then the MR-exp rows of seeds 0-2.
# Two runs at a time start in this order: confidence and CUDA need the same score ensemble (7 x MR-exp, ~10 min of a
# core), so they are kept two places apart; CUDA then starts after confidence has cached it instead of fitting it
# again side by side.
PAPER_ROWS=(gt confidence mr-linear cuda)
MR_EXP_ROWS=(mr-exp mr-exp+cuda)
grid() { bench --envs "${TASKS[@]}" --out "$LOGS/grid" --publish docs/benchmark/grid "$@" --train-args -conf iql_grid; }
step "grid seed 0, the paper's rows"
grid --methods "${PAPER_ROWS[@]}" --seeds 0
step "Tables 8 and 10 on every task (CS, UF, BS+CS, BS+UF; the score ensembles come from grid seed 0's cache of the confidence and CUDA runs)"
[ ${#DRY[@]} -eq 0 ] && python benchmarks/surf_threshold.py --envs "${TASKS[@]}" --seeds 0 --taus 0.999 \
    > "$LOGS/surf_threshold.log" 2>&1 && git add benchmarks/results/surf_threshold.csv \
    && git commit -q -m "benchmark: Tables 8 and 10 rows on the 8 tasks" -- benchmarks/results/surf_threshold.csv
step "grid seed 1, the paper's rows (every task's seed 1 before the SAC datasets: the aggregate's intervals need it)"
grid --methods "${PAPER_ROWS[@]}" --seeds 1
# The LiRE-style button-press-topdown buffer: 3 SB3 SAC runs (seeds 0-2), each until its success rate reaches 50 %,
# at most 100k transitions, concatenated as LiRE's (docs/benchmark.md). The runs are collected side by side (three
# processes on the 2 cores, about 70 min; one after another took about 3.5 h of one core, more than a session), each
# into its own cache entry, which `--runs 3` then concatenates. Seeds 0-3 were published on the buffer of 17 Dec;
# the check below stops before publishing on any other (whether seeded SAC repeats it on a fresh machine is untested).
LIRE=(--envs button-press-topdown --dataset-dir "$LIRE_DIR")
LIRE_RUNS=(--methods gt mr-linear cuda --seeds 0 1 2 3 4 --out "$LOGS/lire-bpt" --publish docs/benchmark/lire_bpt)
LIRE_BUDGET=(--methods gt --seeds 0 --out "$LOGS/lire-budget" --publish docs/benchmark/lire_budget)
SAC_LIRE=(--env button-press-topdown --source sac --steps 100000 --until-success 0.5 --keep-last 100000 --no-progress)
lire_dataset() {
    [ -f "$LIRE_DIR/button-press-topdown.npz" ] && return 0
    step "LiRE-style dataset: 3 SAC runs side by side"
    local pids=()
    for s in 0 1 2; do
        OMP_NUM_THREADS=1 python -m sb3_pref.commands collect "${SAC_LIRE[@]}" --seed $s > "$LOGS/collect-lire-bpt-s$s.log" 2>&1 &
        pids+=($!)
    done
    local failed=""
    for s in 0 1 2; do wait "${pids[$s]}" || failed="$failed $LOGS/collect-lire-bpt-s$s.log"; done
    # a failed run would otherwise be collected again by the --runs 3 call below, one after another (hours)
    [ -n "$failed" ] && { step "LiRE-style SAC run failed:$failed"; return 1; }
    python -m sb3_pref.commands collect "${SAC_LIRE[@]}" --runs 3 --seed 0 --out "$LIRE_DIR/button-press-topdown.npz" \
        > "$LOGS/collect-lire-bpt.log" 2>&1 || { step "LiRE-style dataset failed: $LOGS/collect-lire-bpt.log"; return 1; }
    # the buffer of 17 Dec (docs/benchmark.md): 266,500 transitions, 533 episodes, 19 of them succeeding
    python - "$LIRE_DIR/button-press-topdown.card.json" <<'PY' || { step "not the buffer seeds 0-3 ran on: not publishing"; return 1; }
import json, sys
card = json.load(open(sys.argv[1]))
found = (card["transitions"], card["episodes"], round(card["success_fraction"] * card["episodes"]))
print("[queue] LiRE-style dataset (transitions, episodes, succeeding):", found)
sys.exit(found != (266500, 533, 19))
PY
}
lire() {  # the 5 seeds' runs left, with GT to 300k IQL steps beside them when the session has time for both
    local runs budget
    runs=$(pending "${LIRE[@]}" "${LIRE_RUNS[@]}" --train-args -conf iql_grid)
    budget=$(pending "${LIRE[@]}" "${LIRE_BUDGET[@]}" --train-args -conf iql_budget)
    [ "$runs" -eq 0 ] && [ "$budget" -eq 0 ] && return 0
    [ ! -f "$LIRE_DIR/button-press-topdown.npz" ] && ! fits 130 "the LiRE-style dataset and its runs" && return 0
    if [ ${#DRY[@]} -eq 0 ]; then lire_dataset || return 1; fi
    step "LiRE-style button-press-topdown x 5 seeds ($runs runs left); GT to 300k IQL steps ($budget left: does GT fail there for the budget or for the data?)"
    if [ "$budget" -gt 0 ] && [ "$runs" -gt 0 ] && fits 95 "GT to 300k steps beside the 5 seeds' runs"; then
        bench "${LIRE[@]}" "${LIRE_BUDGET[@]}" --n-jobs 1 --train-args -conf iql_budget &
        local side=$!
        bench "${LIRE[@]}" "${LIRE_RUNS[@]}" --n-jobs 1 --train-args -conf iql_grid
        wait $side
    else
        [ "$runs" -gt 0 ] && bench "${LIRE[@]}" "${LIRE_RUNS[@]}" --train-args -conf iql_grid
        [ "$budget" -gt 0 ] && fits 95 "GT to 300k steps" && bench "${LIRE[@]}" "${LIRE_BUDGET[@]}" --train-args -conf iql_budget
    fi
    return 0
}
# walker-walk: the default 100k-step SAC buffer (one SB3 SAC run, about 77 min of one core beside other jobs), then
# GT, MR-linear and CUDA x 3 seeds
WALKER=(--envs walker-walk --methods gt mr-linear cuda --seeds 0 1 2 --out "$LOGS/walker-walk" --publish docs/benchmark/walker_walk)
walker() {
    local runs
    runs=$(pending "${WALKER[@]}" --train-args -conf iql_grid)
    [ "$runs" -eq 0 ] && return 0
    # the benchmark collects the dataset before the runs (`sb3-pref collect --env walker-walk --seed 0`, cached)
    python -c "import sys; from sb3_pref.data.collect import DEFAULT_SAC_STEPS as n, dataset_path as p
sys.exit(not p('walker-walk', 'sac', None, n, 0).exists())" || fits 150 "the walker-walk dataset and its runs" || return 0
    step "walker-walk x 3 seeds ($runs runs left; its dataset collected first unless cached)"
    bench "${WALKER[@]}" --train-args -conf iql_grid
}

# Grid seed 2 before the LiRE-style step: it gives every task the 3 seeds the issue allows cutting down to (about
# 2.5 h on a bf16 machine), while the LiRE-style buffer must be collected again and may not be the one seeds 0-3 ran
# on. In the session that finds seed 2 done, the LiRE-style step starts first and has the time it needs.
step "grid seed 2, the paper's rows"
grid --methods "${PAPER_ROWS[@]}" --seeds 2
lire
walker
# Does cut 3 cost CUDA sweep? (docs/benchmark.md, "Why CUDA loses on sweep"): the grid's CUDA pairs again, with the
# reward model's step cap (unchanged, ~10 min) and without it (uncapped, ~40 min), seeds 1-2 side by side. It
# needs the grid's own CUDA run folders of sweep (the published ones keep no pairs), so only the machine that ran
# them can; elsewhere it stops at once with cuda_oracle.py's error.
oracle() {
    local s pids=() args=(--grid "$LOGS/grid" --envs sweep --variants unchanged uncapped --out "$LOGS/oracle")
    local v rows=benchmarks/results/cuda_oracle.csv done=1
    for s in 1 2; do for v in unchanged uncapped; do grep -q "^sweep,$s,$v," $rows 2>/dev/null || done=0; done; done
    [ $done -eq 1 ] && { step "cut-3 test: its 4 rows are in $rows"; return 0; }
    for s in 1 2; do  # one results file each: two writers of one CSV would lose each other's rows
        OMP_NUM_THREADS=1 python benchmarks/cuda_oracle.py "${args[@]}" --seeds $s \
            --results "$LOGS/oracle/cut3_seed$s.csv" > "$LOGS/oracle-cut3-s$s.log" 2>&1 &
        pids+=($!)
    done
    wait "${pids[@]}"
    # every run is finished now, so this only adds their rows to the committed CSV
    python benchmarks/cuda_oracle.py "${args[@]}" --seeds 1 2 --results $rows \
        > "$LOGS/oracle-cut3.log" 2>&1 || { step "cut-3 test failed: $LOGS/oracle-cut3*.log"; return 1; }
    git add $rows
    git commit -q -m "benchmark: sweep's CUDA pairs with and without the reward model's step cap" -- $rows
}
step "sweep: CUDA's pairs with and without the reward model's step cap (cut 3), seeds 1-2"
[ ${#DRY[@]} -eq 0 ] && oracle
# The GT budget curves' other seeds (300k steps each, about 42 min two at a time): part 1 asks for 3 seeds, so they
# come before the cut-3 runs below, which go beyond what the issue asks (moved here on 21 Dec, 15:10 UTC). GT has no
# reward model: these runs resume from any 10k-step resume point.
step "budget seeds 1-2"
bench --envs box-close dial-turn sweep-into --methods gt --seeds 1 2 --out "$LOGS/budget" \
    --publish docs/benchmark/budget --train-args -conf iql_budget
# Cut 3 undone for CUDA (the sweep test above: +0.22 on both seeds): the grid's CUDA runs again with the reward
# model's 200 epochs uncapped, seed 1 on every task, then seed 2 (about 45 min a run). The issue cuts the MR-exp
# rows before the reward epochs, so this comes first. Each run's labels, score ensemble and CUDA pairs are the grid
# run's (same seed, cached or recomputed alike); only the reward model's training differs.
UNCAPPED=(--out "$LOGS/grid-uncapped" --publish docs/benchmark/grid_uncapped)
# An uncapped run's reward stage (about 40 min) cannot resume, so none starts in a session's last 50 minutes: the
# step ends there (and the queue goes on to steps whose runs are shorter or resume).
[ -n "$DEADLINE" ] && UNCAPPED+=(--start-before "$(date -d "@$((DEADLINE - 50 * 60))" +%Y-%m-%dT%H:%M:%S)")
step "grid seeds 1-2, CUDA with the reward model's 200 epochs uncapped (cut 3 undone)"
# Not sweep: cuda_oracle.py's uncapped variant is the same run (the same pairs and training; its unchanged variant
# reproduces the grid's sweep runs to the digit), and `benchmarks/cut3.py --oracle` takes its rows.
bench --envs box-close button-press-topdown button-press-topdown-wall dial-turn drawer-open lever-pull sweep-into \
    --methods cuda --seeds 1 2 "${UNCAPPED[@]}" \
    --train-args -conf iql_grid -params reward.max_steps:null
step "grid seeds 0-2, the MR-exp rows"
grid --methods "${MR_EXP_ROWS[@]}" --seeds 0 1 2
# Cut 3 undone for the other augmentation: confidence's ~10,000 SURF pairs are capped the same way as CUDA's, so
# CUDA uncapped against confidence capped would not be a fair comparison. Last since 21 Dec, 16:20 UTC: over CUDA's
# first 10 uncapped pairs undoing the cut gained CUDA +0.01 on average (docs/benchmark.md), so the grid's capped rows stand and
# this is worth its ~6 h only if CUDA's seed 2 changes that.
step "grid seeds 1-2, confidence with the reward model's 200 epochs uncapped (cut 3 undone)"
bench --envs "${TASKS[@]}" --methods confidence --seeds 1 2 "${UNCAPPED[@]}" \
    --train-args -conf iql_grid -params reward.max_steps:null
step "done"
