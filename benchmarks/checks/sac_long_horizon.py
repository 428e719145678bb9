"""Does the fused SAC update stay with SB3's over thousands of steps on real data, or only over the dozen steps of
tests/test_sac_fused.py? From one checkpoint of a SAC collection (its weights, optimizer moments, entropy
coefficient and replay buffer), three models take the same batches and the same actor noise, step after step:

- SB3's ``train()``;
- the fused update (``sb3_pref.algos.sac.SAC``);
- SB3's ``train()`` again, from weights moved one float32 step up (``nextafter``, a relative 2^-24 to 2^-23 each):
  the chaos of the problem itself, the yardstick for the fused update's distance from SB3.

Every ``--every`` steps it prints, for the fused model and for the perturbed one, the relative distance of all the
networks' weights from SB3's model (||w - w_sb3|| / ||w_sb3||) and the three models' critic losses. A fused update
that computes SB3's step drifts from it like the perturbed copy does, by rounding amplified by the dynamics; a
defect shows as a distance that grows much faster, or as losses that part ways.

    python benchmarks/checks/sac_long_horizon.py RUN.run.ckpt [--steps 2000] [--every 200]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3 import SAC as SB3SAC
from stable_baselines3.common.logger import configure

from sb3_pref.algos.sac import SAC as FusedSAC
from sb3_pref.data.collect import checkpoint
from sb3_pref.utils import DataError


class _Spaces(gym.Env):
    """An env with the checkpoint's spaces only: the models train on the restored buffer and never step it."""

    def __init__(self, obs_dim: int, act_dim: int):
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (act_dim,), np.float32)

    def reset(self, *, seed=None, options=None):
        return np.zeros(self.observation_space.shape, np.float32), {}

    def step(self, action):
        return np.zeros(self.observation_space.shape, np.float32), 0.0, False, False, {}


def _load(cls: type, folder: Path, info: dict, arrays: dict) -> SB3SAC:
    sac = {k: v for k, v in (info["settings"].get("sac") or {}).items() if k not in ("buffer_size", "device")}
    n = len(arrays["rb_rewards"])
    env = _Spaces(arrays["rb_observations"].shape[-1], arrays["rb_actions"].shape[-1])
    model = cls("MlpPolicy", env, seed=int(info["settings"]["seed"]), buffer_size=n, device="cpu", **sac)
    model.set_logger(configure(None, [""]))
    weights = th.load(info["path"] / "weights.pt", weights_only=True)
    model.set_parameters(weights["params"], exact_match=True)
    if weights["log_ent_coef"] is not None:
        with th.no_grad():
            model.log_ent_coef.copy_(weights["log_ent_coef"])
    buf = model.replay_buffer
    for key in checkpoint._BUFFER_KEYS:
        getattr(buf, key)[:n] = arrays[f"rb_{key}"]
    buf.pos, buf.full = 0, True
    model._n_updates = 0
    return model


def _flat(model: SB3SAC) -> th.Tensor:
    return th.cat([p.detach().reshape(-1) for p in model.policy.parameters()])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("ckpt", type=Path, help="a SAC collection's checkpoint folder (OUT.run.ckpt)")
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--every", type=int, default=200)
    p.add_argument("--batch-size", type=int, default=256)
    args = p.parse_args(argv)
    try:
        info = checkpoint.read_pointer(args.ckpt)
        if info is None:
            raise DataError(f"no checkpoint ({checkpoint.LATEST} missing)", args.ckpt)
    except DataError as exc:
        print(f"sac_long_horizon.py: error: {exc}", file=sys.stderr)
        return 2
    th.set_num_threads(1)
    with np.load(info["path"] / "arrays.npz") as npz:
        arrays = {k: npz[k] for k in npz.files if k.startswith("rb_")}
    sb3, fused, perturbed = (_load(c, args.ckpt, info, arrays) for c in (SB3SAC, FusedSAC, SB3SAC))
    with th.no_grad():
        for q in perturbed.policy.parameters():
            q.copy_(th.nextafter(q, th.full_like(q, float("inf"))))  # one float32 step up, every weight
    print(f"checkpoint {info['path'].name} (step {info['step']:,}); {len(arrays['rb_rewards']):,} transitions; "
          f"SAC {json.dumps(info['settings'].get('sac'))}")
    print("| updates | fused: distance from SB3 | perturbed SB3: distance from SB3 | critic loss: SB3 | fused | perturbed |")
    print("|---|---|---|---|---|---|")
    w0 = _flat(sb3)
    for k in range(1, args.steps + 1):
        losses = []
        for model in (sb3, fused, perturbed):
            np.random.seed(k)  # the batch indices
            th.manual_seed(k)  # the actor noise
            model.train(1, args.batch_size)
            losses.append(model.logger.name_to_value["train/critic_loss"])
        if k % args.every == 0 or k == 1:
            ref = _flat(sb3)
            d_f, d_p = (float((_flat(m) - ref).norm() / ref.norm()) for m in (fused, perturbed))
            print(f"| {k:,} | {d_f:.2e} | {d_p:.2e} | {losses[0]:.4g} | {losses[1]:.4g} | {losses[2]:.4g} |")
    moved = float((_flat(sb3) - w0).norm() / w0.norm())
    print(f"SB3's own weights moved {moved:.2e} (relative) over the {args.steps:,} updates")
    return 0


if __name__ == "__main__":
    sys.exit(main())
