#!/usr/bin/env bash
# Issue 15's remaining runs, in priority order, for a session to start and leave running (docs/benchmark.md,
# "Issue 15, part 2"). Every step is resumable: a published run is skipped, a killed run continues from its last
# resume point (same machine), a dataset already collected is loaded. Run it from the repo root in the README's
# venv; each finished run is committed under docs/benchmark/<grid>/ as it completes.
#   bash benchmarks/issue15_queue.sh            # everything left, two runs at a time
#   bash benchmarks/issue15_queue.sh --dry-run  # what each step would run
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

# 2. The paper's rows (GT, MR-linear, confidence, CUDA) before the MR-exp rows everywhere, since the issue cuts the
#    MR-exp rows first and seeds (down to 3) second: grid seed 0 (paper's rows), Tables 8 / 10, grid seed 1 (paper's
#    rows), grid seed 2 (paper's rows) with the SAC datasets collected beside it, the LiRE-style task and
#    walker-walk, then the MR-exp rows of seeds 0-2.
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
# The two SAC datasets, collected in the background (one core each) while grid seed 2 runs: LiRE-style
#    button-press-topdown (3 SAC runs, each SAC's replay buffer until its success rate reaches 50 %, at most 100k
#    transitions, concatenated as LiRE's; each run is cached, so a killed collection restarts at its run) and
#    walker-walk (the default 100k-step SAC buffer, which the benchmark would otherwise collect before starting any
#    walker-walk run). The machine is oversubscribed until they finish, but no core waits.
COLLECT=()
if [ ${#DRY[@]} -eq 0 ]; then
    step "SAC datasets (background)"
    if [ ! -f "$LIRE_DIR/button-press-topdown.npz" ]; then
        OMP_NUM_THREADS=1 python -m sb3_pref.cli collect --env button-press-topdown --source sac --steps 100000 \
            --until-success 0.5 --keep-last 100000 --runs 3 --seed 0 --out "$LIRE_DIR/button-press-topdown.npz" \
            --no-progress > "$LOGS/collect-lire-bpt.log" 2>&1 &
        COLLECT+=($!)
    fi
    OMP_NUM_THREADS=1 python -m sb3_pref.cli collect --env walker-walk --seed 0 --no-progress \
        > "$LOGS/collect-walker-walk.log" 2>&1 &
    COLLECT+=($!)
fi

step "grid seed 2, the paper's rows"
grid --methods "${PAPER_ROWS[@]}" --seeds 2
[ ${#COLLECT[@]} -gt 0 ] && { step "waiting for the datasets"; wait "${COLLECT[@]}"; }
step "LiRE-style button-press-topdown x 5 seeds"
# --dataset-dir falls back to the scripted dataset when the file is missing: never publish that as this task
if [ ! -f "$LIRE_DIR/button-press-topdown.npz" ]; then
    step "no $LIRE_DIR/button-press-topdown.npz: stop here"
    [ ${#DRY[@]} -eq 0 ] && exit 1
fi
bench --envs button-press-topdown --methods gt mr-linear cuda --seeds 0 1 2 3 4 --out "$LOGS/lire-bpt" \
    --dataset-dir "$LIRE_DIR" --publish docs/benchmark/lire_bpt --train-args -conf iql_grid
step "LiRE-style button-press-topdown: GT to 300k IQL steps (does GT fail there for the budget or for the data?)"
bench --envs button-press-topdown --methods gt --seeds 0 --out "$LOGS/lire-budget" --dataset-dir "$LIRE_DIR" \
    --publish docs/benchmark/lire_budget --train-args -conf iql_budget
step "walker-walk x 3 seeds"
bench --envs walker-walk --methods gt mr-linear cuda --seeds 0 1 2 --out "$LOGS/walker-walk" \
    --publish docs/benchmark/walker_walk --train-args -conf iql_grid
step "grid seeds 0-2, the MR-exp rows"
grid --methods "${MR_EXP_ROWS[@]}" --seeds 0 1 2

# 3. The GT budget curves' other seeds (300k steps each).
step "budget seeds 1-2"
bench --envs box-close dial-turn sweep-into --methods gt --seeds 1 2 --out "$LOGS/budget" \
    --publish docs/benchmark/budget --train-args -conf iql_budget
step "done"
