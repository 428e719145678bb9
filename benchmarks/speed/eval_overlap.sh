#!/usr/bin/env bash
# In-training evaluation beside the training against a synchronous one, interleaved on a warm stage cache.
#
#   bash benchmarks/speed/eval_overlap.sh [REPS [STEPS FREQ EPISODES]] [-- more zoo/train.py arguments]
#
# Runs the same box-close run (STEPS gradient steps, default 1000, an evaluation of EPISODES episodes, default 4,
# every FREQ steps, default 250) REPS times (default 2) in each of three ways, interleaved: no in-training
# evaluation (the training alone), eval.overlap:false and eval.overlap:true (two evaluation workers), and prints the
# training phase's seconds ("iql: done in"), the seconds the evaluations held it (at evaluation steps and waiting
# for the last result), the command's wall clock, its ratio to the training alone, and the load average before
# each run. The first run collects the dataset and fills the stage cache ($SB3_PREF_DATA).
set -euo pipefail
reps="${1:-2}"; shift || true
steps=1000 freq_eval=250 episodes=4
if [[ $# -ge 3 && "$1" != "--" ]]; then steps="$1" freq_eval="$2" episodes="$3"; shift 3; fi
[[ "${1:-}" == "--" ]] && shift
out="$(mktemp -d)"
base=(--env box-close --eval-episodes "$episodes" --n-eval-envs 2 --n-feedback 50 --seed 0 --verbose 1 -f "$out")
params=(data.n_episodes:20 feedback.segment_length:25 score.n_epochs:1 reward.n_epochs:1 augmentation.n_pairs:200
        augmentation.n_candidates:200 "final_eval_episodes:$episodes" log_interval:250)
echo "$(lscpu | grep 'Model name' | sed 's/  */ /g'), $(python -c 'import os; print(len(os.sched_getaffinity(0)))') cores"
python zoo/train.py "${base[@]}" -n 10 --eval-freq -1 "$@" -params "${params[@]}" > "$out/warm.log" 2>&1  # the cache
printf "%-8s %4s %10s %8s %10s %12s %s\n" mode rep train_s held_s wall_s wall/train0 load
declare -A train0
for rep in $(seq "$reps"); do
  for mode in none sync overlap; do
    case "$mode" in
      none) freq=-1 extra=() ;;
      sync) freq="$freq_eval" extra=(eval.overlap:false) ;;
      overlap) freq="$freq_eval" extra=(eval.overlap:true) ;;
    esac
    load="$(cut -d' ' -f1-3 /proc/loadavg)"
    start=$(date +%s.%N)
    python zoo/train.py "${base[@]}" -n "$steps" --eval-freq "$freq" "$@" -params "${params[@]}" "${extra[@]}" \
      > "$out/$mode-$rep.log" 2>&1
    wall=$(python -c "import time; print(f'{time.time() - $start:.1f}')")
    train=$(grep -oE '^\[sb3-pref\] iql: done in [0-9.]+' "$out/$mode-$rep.log" | grep -oE '[0-9.]+$')
    held=$(grep -oE 'evaluations held it [0-9.]+' "$out/$mode-$rep.log" | grep -oE '[0-9.]+$' || echo 0)
    [[ "$mode" == none ]] && train0[$rep]="$train"
    ratio=$(python -c "print(f'{$wall / ${train0[$rep]}:.3f}')")
    printf "%-8s %4s %10s %8s %10s %12s %s\n" "$mode" "$rep" "$train" "$held" "$wall" "$ratio" "$load"
  done
done
echo "logs: $out"
