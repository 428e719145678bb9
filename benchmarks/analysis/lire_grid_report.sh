#!/usr/bin/env bash
# Every table and figure of docs/benchmark.md's LiRE-style grid, regenerated from the committed results; no run is
# repeated and nothing is collected. In order: the grid's tables, statistics and figures (all seeds, and seeds 0-2,
# which every task has), the label-draw check, the comparison with the scripted grid, and the buffers' table and figure.
#   bash benchmarks/analysis/lire_grid_report.sh            # from the repository root, in the project's venv
set -euo pipefail
cd "$(dirname "$0")/../.."
tasks=(box-close button-press-topdown button-press-topdown-wall dial-turn drawer-open lever-pull sweep sweep-into)
grid=docs/benchmark/lire_grid
[[ -f $grid/results.csv ]] || { echo "lire_grid_report.sh: error: $grid/results.csv: no such file (no published run)" >&2; exit 2; }
seeds=$(python -c "import pandas as pd; print(' '.join(map(str, sorted(pd.read_csv('$grid/results.csv').seed.unique()))))")
python zoo/benchmark.py --envs "${tasks[@]}" --methods gt mr-linear confidence cuda --seeds $seeds \
    --out $grid --results $grid/results.csv
python zoo/benchmark.py --envs "${tasks[@]}" --methods gt mr-linear confidence cuda --seeds 0 1 2 \
    --out $grid/seeds_0-2 --results $grid/results.csv
pair_sets=(--pair-set "0=$grid/results.csv")
for k in 1 2; do
    if [[ -f docs/benchmark/lire_pairs_$k/results.csv ]]; then
        pair_sets+=(--pair-set "$k=docs/benchmark/lire_pairs_$k/results.csv")
    fi
done
if (( ${#pair_sets[@]} > 2 )); then
    python benchmarks/analysis/label_draws.py "${pair_sets[@]}" --envs button-press-topdown sweep-into --seeds 0 1 2 \
        --out docs/benchmark/lire_pairs.md
fi
# the comparison needs a task with CUDA and MR-linear runs of one seed; a grid that has none yet skips it
if python -c "import pandas as pd, sys; r = pd.read_csv('$grid/results.csv'); m = r.groupby(['env', 'seed']).method.agg(set)
sys.exit(0 if any({'cuda', 'mr-linear'} <= s for s in m) else 1)"; then
    python benchmarks/analysis/data_kind.py --scripted docs/benchmark/grid/results.csv --lire $grid/results.csv \
        --seeds 0 1 2 --scripted-data benchmarks/results/scripted_datasets.csv \
        --lire-data benchmarks/results/lire_buffers.csv --out $grid/data_kind.md --figure $grid/data_kind.png
else
    echo "lire_grid_report.sh: no task has CUDA and MR-linear runs of one seed yet: data_kind.py skipped"
fi
python benchmarks/analysis/lire_buffers.py table
python benchmarks/analysis/lire_buffers.py plot docs/figures/lire_buffers.png
