"""Train a policy from preferences, rl-baselines3-zoo style (same code as ``sb3-pref train``).

    python zoo/train.py --algo iql --env box-close --augment cuda --seed 0
    python zoo/train.py --algo iql --env box-close --feedback-file labels.csv -params augmentation.z:2.5 -n 50000

Run ``python zoo/train.py --help`` for every flag; the flags are in ``sb3_pref/commands/train.py``, the run in ``sb3_pref/zoo/experiment.py``.
"""

import sys

from sb3_pref.commands.train import main

if __name__ == "__main__":
    sys.exit(main())
