"""Benchmark grid: tasks x methods x seeds through ``sb3-pref train``, then tables and figures like the paper's Table 2.

    python zoo/benchmark.py --envs box-close dial-turn sweep-into --methods mr-linear cuda confidence gt \\
        --seeds 0 1 2 -n 50000 --n-jobs 2 --out benchmark/reduced

Each run goes to ``<out>/runs/<env>/<method>/seed_<s>/`` (a normal zoo log folder). A run whose folder already holds
a ``summary.json`` is skipped, so an interrupted benchmark resumes where it stopped. Results: ``<out>/results.csv``
(one row per run), ``<out>/table.csv`` and ``<out>/table.md`` (mean +/- std per method and task, plus agreement and
KL of the augmented pairs), ``<out>/curves.png`` (learning curves) and ``<out>/bars.png``.
"""

# The flags are in sb3_pref/commands/benchmark.py, the code in sb3_pref/zoo/benchmark.py (also `sb3-pref benchmark`); this script is rl-zoo's entry point.
import sys

from sb3_pref.commands.benchmark import main

if __name__ == "__main__":
    sys.exit(main())
