"""Load a trained run, evaluate it, and record a video where rendering works (rl-baselines3-zoo style).

    python zoo/enjoy.py --algo iql --env box-close -f logs                # the latest run of box-close, 5 episodes
    python zoo/enjoy.py --run logs/iql/box-close_3 --n-episodes 10 --video out.gif
    python zoo/enjoy.py --env box-close -n 1000 --load-best               # 1000 timesteps of best_model.zip
    python zoo/enjoy.py --env box-close --load-checkpoint 20000 --stochastic --no-render

rl-zoo's flags: ``-n`` counts timesteps (the episodes that finish within them are reported), ``--n-episodes``
counts episodes; ``--load-best`` loads ``<run>/best_model.zip``, ``--load-checkpoint N`` loads
``<run>/rl_model_N_steps.zip`` (SB3's ``CheckpointCallback`` names), ``--load-last-checkpoint`` the latest one;
``--stochastic`` samples actions (the default is deterministic); ``--no-render`` skips the video.

Every env that renders (``render_mode="rgb_array"``: MetaWorld, DMControl, the point env, most gymnasium ids) is
recorded. MuJoCo renders offscreen with ``MUJOCO_GL=osmesa`` (``apt-get install -y libosmesa6``) when no display is
set. Videos are written with imageio: ``.mp4`` needs ``imageio-ffmpeg``; ``.gif`` always works.
"""

# The flags are in sb3_pref/commands/enjoy.py, the code in sb3_pref/zoo/enjoy.py (also `sb3-pref enjoy`); this script is rl-zoo's entry point.
import sys

from sb3_pref.commands.enjoy import main

if __name__ == "__main__":
    sys.exit(main())
