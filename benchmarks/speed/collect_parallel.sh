#!/usr/bin/env bash
# Scripted collection in worker processes against one process, interleaved; checks that the bytes agree.
#
#   bash benchmarks/speed/collect_parallel.sh [EPISODES] [REPS]
#
# Collects EPISODES (default 20) box-close episodes of 500 steps with --n-jobs 1 and --n-jobs 2, REPS times
# (default 2) each, interleaved, and prints each run's wall clock, the ratio to the one-process run of the same
# rep, the load average before the run, and whether the .npz files are byte-identical.
set -euo pipefail
episodes="${1:-20}" reps="${2:-2}"
out="$(mktemp -d)"
echo "$(lscpu | grep 'Model name' | sed 's/  */ /g'), $(python -c 'import os; print(len(os.sched_getaffinity(0)))') cores"
printf "%-7s %4s %8s %8s %s\n" n_jobs rep wall_s ratio load
for rep in $(seq "$reps"); do
  for jobs in 1 2; do
    mkdir -p "$out/j$jobs"
    load="$(cut -d' ' -f1-3 /proc/loadavg)"
    start=$(date +%s.%N)
    sb3-pref collect --env box-close --episodes "$episodes" --seed 0 --n-jobs "$jobs" --out "$out/j$jobs/d.npz" \
      --force --no-progress > "$out/j$jobs-$rep.log" 2>&1
    wall=$(python -c "import time; print(f'{time.time() - $start:.1f}')")
    [[ "$jobs" == 1 ]] && one="$wall"
    printf "%-7s %4s %8s %8s %s\n" "$jobs" "$rep" "$wall" "$(python -c "print(f'{$one / $wall:.2f}x')")" "$load"
  done
  cmp -s "$out/j1/d.npz" "$out/j2/d.npz" && echo "rep $rep: byte-identical" || { echo "rep $rep: BYTES DIFFER"; exit 1; }
done
