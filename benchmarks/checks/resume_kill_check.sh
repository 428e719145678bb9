#!/usr/bin/env bash
# A real kill and resume on MetaWorld (docs/zoo.md#resuming-a-killed-run): the same short box-close GT run twice,
# the second SIGKILLed just after its resume point at step 400 and continued with --resume; prints whether the
# final weights, evaluations and final return equal the uninterrupted run's. About 3 minutes on 2 CPU cores.
#   bash benchmarks/checks/resume_kill_check.sh [work-dir]
#   TRAIN="python -m sb3_pref.commands.main train" bash benchmarks/checks/resume_kill_check.sh [work-dir]   # through `sb3-pref train`
set -euo pipefail
WORK=${1:-$(mktemp -d)}
mkdir -p "$WORK"
export MUJOCO_GL=${MUJOCO_GL:-osmesa} OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
ARGS=(--algo iql --env box-close --reward gt --augment none -n 600 --eval-freq 200 --eval-episodes 2 --verbose 1
      -params final_eval_episodes:2 log_interval:100)
read -r -a TRAIN <<< "${TRAIN:-python -m sb3_pref.commands.train}"
"${TRAIN[@]}" "${ARGS[@]}" -f "$WORK/whole" > "$WORK/whole.log" 2>&1
"${TRAIN[@]}" "${ARGS[@]}" -f "$WORK/killed" > "$WORK/killed.log" 2>&1 &
PID=$!
RUN="$WORK/killed/iql/box-close_1"
until [ -f "$RUN/resume_400.pt" ]; do sleep 0.2; done
sleep 0.5
kill -9 "$PID"
wait "$PID" || true
echo "killed at: $(python -c "import json; print(json.load(open('$RUN/resume.json'))['step'])") (state: $(python -c "
from sb3_pref.zoo.run_folder import run_state; print(run_state('$RUN'))"))"
"${TRAIN[@]}" --resume "$RUN" > "$WORK/resumed.log" 2>&1
python - "$WORK/whole/iql/box-close_1" "$RUN" <<'PY'
import json, sys
import numpy as np, torch
from sb3_pref import IQL
a, b = sys.argv[1:]
sa, sb = (IQL.load(f"{run}/box-close.zip").policy.state_dict() for run in (a, b))
print("weights identical:", all(torch.equal(sa[k], sb[k]) for k in sa))
with np.load(f"{a}/evaluations.npz") as x, np.load(f"{b}/evaluations.npz") as y:
    print("evaluations identical:", all(np.array_equal(x[k], y[k]) for k in x.files))
ra, rb = (json.load(open(f"{run}/summary.json")) for run in (a, b))
print("final mean return:", ra["mean_return"], rb["mean_return"], "| resumed at step", rb["resumed_at_step"])
PY
