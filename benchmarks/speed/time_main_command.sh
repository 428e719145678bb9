#!/usr/bin/env bash
# Time the README's main command (or any zoo/train.py arguments) from a clean clone with an empty cache.
#
#   bash benchmarks/speed/time_main_command.sh [--venv PATH] [--ref COMMIT] [-- zoo/train.py arguments]
#
# Clones this repository at COMMIT (default HEAD) into a temporary folder, makes a fresh venv there with the
# README's install command (or uses --venv PATH, with PYTHONPATH pointing at the clone so that the clone's code is
# what runs), points $SB3_PREF_DATA at an empty folder, and runs
#   /usr/bin/time -v python zoo/train.py --algo iql --env box-close <arguments>
# Prints the wall clock, the peak memory and the stage lines of the run's log; the log stays in the clone. The wall
# clock and each stage's seconds go to benchmarks/results/speed/time_main_command.csv (benchmarks/speed/harness.py).
set -euo pipefail
repo="$(cd "$(dirname "$0")/../.." && pwd)"
venv="" ref="HEAD"
while [[ $# -gt 0 ]]; do
  case "$1" in
    --venv) venv="$(cd "$2" && pwd)"; shift 2 ;;  # absolute: the run happens in the clone
    --ref) ref="$2"; shift 2 ;;
    --) shift; break ;;
    *) echo "unknown option $1" >&2; exit 2 ;;
  esac
done
work="$(mktemp -d)"
git clone -q "$repo" "$work/clone"
git -C "$work/clone" checkout -q "$ref"
cd "$work/clone"
if [[ -z "$venv" ]]; then
  python3 -m venv .venv && . .venv/bin/activate
  pip install -q "torch==2.13.0" -e ".[all]"
else
  . "$venv/bin/activate"
  export PYTHONPATH="$work/clone"
fi
export SB3_PREF_DATA="$work/data" MUJOCO_GL="${MUJOCO_GL:-osmesa}"
echo "clone $work/clone at $(git rev-parse --short HEAD), cache $SB3_PREF_DATA, load $(cut -d' ' -f1-3 /proc/loadavg)"
/usr/bin/time -v python zoo/train.py --algo iql --env box-close "$@" > run.log 2> time.log || { tail -20 run.log time.log; exit 1; }
grep -E '^\[sb3-pref\] .*(done in|success_rate)' run.log
grep -E 'Elapsed \(wall clock\)|Maximum resident' time.log
echo "log: $work/clone/run.log, load after: $(cut -d' ' -f1-3 /proc/loadavg)"
wall=$(python - time.log <<'PY'
import re, sys
h, m, s = re.search(r"Elapsed \(wall clock\).*: (?:(\d+):)?(\d+):([\d.]+)", open(sys.argv[1]).read()).groups()
print(int(h or 0) * 3600 + int(m) * 60 + float(s))
PY
)
params="{\"args\": \"$*\", \"ref\": \"$(git rev-parse --short HEAD)\", \"SB3_PREF_GEMM\": \"${SB3_PREF_GEMM:-}\"}"
rows=("main command: total" "$wall")
while IFS=$'\t' read -r stage seconds; do
  rows+=("main command: $stage" "$seconds")
done < <(grep -oE '^\[sb3-pref\] [a-z_ -]+: done in [0-9.]+ s' run.log | sed -E 's/^\[sb3-pref\] (.*): done in ([0-9.]+) s/\1\t\2/')
python "$repo/benchmarks/speed/harness.py" record time_main_command "${rows[@]}" --params "$params" \
  --csv "$repo/benchmarks/results/speed/time_main_command.csv"   # one run: the rows share their time stamp
