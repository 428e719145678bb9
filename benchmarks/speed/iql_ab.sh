#!/usr/bin/env bash
# Time IQL's gradient step at two commits, alternating: benchmarks/speed/iql_ab.sh OLD_REV [NEW_REV] [ROUNDS]
# Each round runs benchmarks/speed/iql_throughput.py (2 threads, 300 steps x 5 blocks, with the autograd path) on a
# `git archive` of OLD_REV, then of NEW_REV (default: the working tree). Pause other CPU jobs first.
# Rows go to benchmarks/results/speed/iql_throughput.csv, tagged old@OLD_REV / new@NEW_REV.
set -euo pipefail
cd "$(dirname "$0")/../.."
old=$1 new=${2:-} rounds=${3:-2}
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
mkdir -p "$tmp/old" && git archive "$old" | tar -x -C "$tmp/old"
if [ -n "$new" ]; then mkdir -p "$tmp/new" && git archive "$new" | tar -x -C "$tmp/new"; src_new=$tmp/new; else src_new=$PWD; fi
uptime
for round in $(seq "$rounds"); do
  for side in old new; do
    src=$tmp/old rev=$old; [ "$side" = new ] && src=$src_new rev=${new:-worktree}
    echo "== $side ($src) round $round"
    PYTHONPATH=$src python benchmarks/speed/iql_throughput.py --threads 2 --steps 300 --repeats 5 --autograd \
      --tag "$side@$rev" | tail -5
  done
done
