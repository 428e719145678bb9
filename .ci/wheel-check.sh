#!/usr/bin/env bash
# The wheel works on its own: build it, install it (core dependencies only) into a fresh venv, and run a tiny
# `sb3-pref train` from a directory outside the repository (the paper's defaults come from the packaged YAMLs).
set -euo pipefail
cd "$(dirname "$0")/.."
repo="$(pwd)"
work="$(mktemp -d)"
python -m pip wheel -q --no-deps -w "$work/dist" .
# The MIT LICENSE ships in the wheel's dist-info (PEP 639: .dist-info/licenses/LICENSE) and the metadata names it.
python - "$work"/dist/sb3_pref-*.whl <<'PY'
import sys, zipfile
names = zipfile.ZipFile(sys.argv[1]).namelist()
lic = [n for n in names if n.endswith(".dist-info/licenses/LICENSE")]
assert lic, f"no LICENSE in the wheel's dist-info: {[n for n in names if '.dist-info/' in n]}"
text = zipfile.ZipFile(sys.argv[1]).read(lic[0]).decode()
assert text.startswith("MIT License") and "the sb3-pref authors" in text, text[:200]
meta = zipfile.ZipFile(sys.argv[1]).read(next(n for n in names if n.endswith(".dist-info/METADATA"))).decode()
assert "License-Expression: MIT" in meta and "License-File: LICENSE" in meta, meta[:800]
PY
python3 -m venv "$work/venv"
"$work/venv/bin/python" -m pip install -q --upgrade pip
"$work/venv/bin/pip" install -q "torch==2.13.0" "$work"/dist/sb3_pref-*.whl
cd "$work"
export SB3_PREF_DATA="$work/cache"
"$work/venv/bin/python" - <<'PY'
from importlib.resources import files
import sb3_pref
assert "site-packages" in sb3_pref.__file__, sb3_pref.__file__  # the wheel, not the checkout
assert files("sb3_pref").joinpath("hyperparams", "iql.yml").is_file()
PY
"$work/venv/bin/sb3-pref" train --algo iql --env point-reach -n 50 --eval-freq -1 --n-feedback 30 -f logs --verbose 0 \
  -params data.source:policy data.policy:random data.n_episodes:20 feedback.segment_length:10 score.n_epochs:1 score.n_members:2 reward.n_epochs:1 \
  augmentation.n_pairs:50 augmentation.n_candidates:100 augmentation.k_max:6 final_eval_episodes:2
test -f logs/iql/point-reach_1/summary.json
grep -q "n_timesteps: 50" logs/iql/point-reach_1/config.yml
grep -q "iql.yml:point-reach" logs/iql/point-reach_1/config.yml   # the packaged hyperparameters were read
"$work/venv/bin/sb3-pref" enjoy --run logs/iql/point-reach_1 --n-episodes 2 --no-render
"$work/venv/bin/sb3-pref" benchmark --envs point-reach --methods cuda gt --seeds 0 --out bench --dry-run \
  --train-args -conf cpu_grid | grep -c "\[pending\]" | grep -qx 2
# A new user's first run: the README's quick start from an empty folder, on the packaged point-reach defaults
# (a scripted dataset in seconds, no SAC collection), within 2 minutes on 2 cores.
mkdir "$work/first" && cd "$work/first"
start=$(date +%s)
"$work/venv/bin/sb3-pref" train --env point-reach --verbose 0
took=$(( $(date +%s) - start ))
test -f logs/iql/point-reach_1/summary.json
echo "wheel check: sb3-pref train --env point-reach from an empty folder took ${took} s"
[ "$took" -le 120 ] || { echo "wheel check: the quick start took ${took} s, over 120 s" >&2; exit 1; }
echo "wheel check: ok ($work)"
cd "$repo"
rm -rf "$work"
