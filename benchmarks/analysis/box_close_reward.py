"""Box-close's ground-truth reward, term by term, along a SAC collection's episodes and along MetaWorld's scripted
expert: where the collection's policy has settled, and what the reward pays on the way from there to the lid.

MetaWorld's box-close reward (``SawyerBoxCloseEnvV3.compute_reward``, reward version v2) is
``(2 * hamacher(grab, ready) + 8 * lifted) * upright`` (10 * upright on success), with
``grab = (action[3] + 1) / 2`` (the gripper command), ``ready = hamacher(above_floor, in_place)`` (the hand near the
lid's handle and above a funnel around it), ``lifted`` (0.2 for the lid off the table, plus 0.8 x the lid's
nearness to the box, a long-tailed term that pays about 0.08 wherever the lid is) and ``upright`` (the lid's
orientation). The terms are MetaWorld's own functions (``_reward_pos``, ``_reward_grab_effort``,
``_reward_quat``); only ``above_floor`` and ``in_place``, which ``_reward_pos`` multiplies before returning, are
recomputed here from its formulas. Each SAC transition's reward is recomputed from its next observation and its
action and compared with the stored reward, so the table is checked against what the collection was paid.

The expert's episodes run in the env that ``sb3-pref collect`` uses (``make_env("box-close")``, random goals),
seeds 0..N-1, split into the scripted policy's phases: above the lid (moving in the plane at height 0.2),
descending onto the handle, lifting, and carrying to the box.

    python benchmarks/analysis/box_close_reward.py lire_buffers/box-close.run.ckpt --last 100 --expert 20
"""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path

import numpy as np

from sb3_pref.data import OfflineDataset
from sb3_pref.data.collect import checkpoint
from sb3_pref.utils import DataError

TERMS = ("grab", "above_floor", "in_place", "ready", "lifted", "upright", "reward")
PHASES = ("above the lid", "descending", "lifting", "to the box")


def terms(next_obs: np.ndarray, actions: np.ndarray) -> dict[str, np.ndarray]:
    """Each reward term per step (rows: transitions), from the next observation and the action."""
    from metaworld.utils import reward_utils
    from metaworld.envs.sawyer_box_close_v3 import SawyerBoxCloseEnvV3 as Env

    out: dict[str, list[float]] = {k: [] for k in (*TERMS, "success")}
    for obs, act in zip(np.asarray(next_obs, np.float64), np.asarray(actions, np.float64), strict=True):
        target = obs[36:39]
        hand, lid = obs[:3], obs[4:7] + np.array([0.0, 0.0, 0.02])
        radius = np.linalg.norm(hand[:2] - lid[:2])
        floor = 0.0 if radius <= 0.02 else 0.04 * np.log(radius - 0.02) + 0.4
        above = 1.0 if hand[2] >= floor else reward_utils.tolerance(
            floor - hand[2], bounds=(0.0, 0.01), margin=floor / 2.0, sigmoid="long_tail")  # fmt: skip
        in_place = reward_utils.tolerance(float(np.linalg.norm(hand - lid)), bounds=(0, 0.02), margin=0.5,
                                          sigmoid="long_tail")  # fmt: skip
        ready, lifted = Env._reward_pos(obs, target)
        grab, upright = Env._reward_grab_effort(act), Env._reward_quat(obs)
        success = bool(np.linalg.norm(obs[4:7] - target) < 0.08)
        reward = 10.0 if success else 2.0 * reward_utils.hamacher_product(grab, ready) + 8.0 * lifted
        for k, v in zip((*TERMS, "success"), (grab, above, in_place, ready, lifted, upright, reward * upright, success),
                        strict=True):
            out[k].append(float(v))
    return {k: np.asarray(v) for k, v in out.items()}


def load_episodes(path: Path) -> tuple[OfflineDataset, str]:
    """A buffer, or the finished episodes of a running collection's checkpoint folder."""
    if path.is_dir():
        step, episodes, _ = checkpoint.peek(path)
        if not episodes:
            raise DataError(f"no finished episode yet at step {step}", path)
        return OfflineDataset.from_episodes(episodes), f"checkpoint at step {step:,}"
    return OfflineDataset.load(path), path.name


def closest(data: OfflineDataset) -> np.ndarray:
    """Each episode's closest approach of the hand to the lid's handle (m)."""
    obs = data.next_observations
    gap = np.linalg.norm(obs[:, :3] - obs[:, 4:7] - np.array([0.0, 0.0, 0.02]), axis=1)
    return np.minimum.reduceat(gap, data.episode_starts[:-1])


def expert_episodes(n: int, closed: bool = False) -> list[dict[str, np.ndarray]]:
    """MetaWorld's scripted box-close expert in the collection's env, seeds 0..n-1: next observations, actions
    and the phase of each step (the policy's own branch, read off the observation it acted on). ``closed``: the
    expert's moves with the gripper commanded shut at every step (action[3] = 1), as the SAC policy holds it."""
    from metaworld.policies import ENV_POLICY_MAP

    from sb3_pref.envs import make_env

    warnings.filterwarnings("ignore", message="Constant\\(s\\) may be too high", category=UserWarning)
    policy, env = ENV_POLICY_MAP["box-close-v3"](), make_env("box-close")
    runs = []
    for seed in range(n):
        obs, _ = env.reset(seed=seed)
        nexts, acts, phases, rewards, successes = [], [], [], [], []
        done = False
        while not done:
            hand, lid = obs[:3], obs[4:7] + np.array([0.0, 0.0, 0.02])
            if np.linalg.norm(hand[:2] - lid[:2]) > 0.01:
                phase = 0
            elif abs(hand[2] - lid[2]) > 0.05:
                phase = 1
            elif abs(hand[2] - 0.15) > 0.04:
                phase = 2
            else:
                phase = 3
            act = np.clip(policy.get_action(obs), -1.0, 1.0).astype(np.float32)
            if closed:
                act[3] = 1.0
            obs, reward, term, trunc, info = env.step(act)
            nexts.append(obs), acts.append(act), phases.append(max(phase, phases[-1] if phases else 0))
            rewards.append(reward), successes.append(info.get("success", 0.0) >= 1.0)
            done = term or trunc or successes[-1]
        runs.append({"next_observations": np.asarray(nexts), "actions": np.asarray(acts),
                     "phase": np.asarray(phases), "rewards": np.asarray(rewards),
                     "successes": np.asarray(successes)})  # fmt: skip
    env.close()
    return runs


def _row(label: str, t: dict[str, np.ndarray], mask: np.ndarray, extra: str) -> str:
    cells = " | ".join(f"{t[k][mask].mean():.2f}" for k in TERMS)
    return f"| {label} | {mask.sum():,} | {cells} | {extra} |"


def report(path: Path, last: int, n_expert: int) -> str:
    full, where = load_episodes(path)
    first = max(full.n_episodes - last, 0)
    data, where = full.subset(np.arange(first, full.n_episodes)), f"{where}, episodes {first + 1}-{full.n_episodes}"
    near = closest(full)
    t = terms(data.next_observations, data.actions)
    err = float(np.abs(t["reward"] - data.rewards).max())
    hand_lid = np.linalg.norm(data.next_observations[:, :3] - data.next_observations[:, 4:7], axis=1)
    z = data.next_observations[:, 2]
    head = ["| steps | n | " + " | ".join(TERMS) + " | hand |", "|---|" + "---|" * (len(TERMS) + 2)]
    lines = [f"SAC: {where}; recomputed reward against the stored one: largest difference {err:.2g}. Over all "
             f"{full.n_episodes:,} episodes, the hand's closest approach to the handle: {near.min():.3f} m; "
             f"episodes within 5 cm: {(near < 0.05).sum()}", "", *head]  # fmt: skip
    lines.append(_row("SAC, every step", t, np.ones(len(z), bool),
                      f"{np.median(hand_lid):.3f} m from the lid, height {np.median(z):.3f}"))  # fmt: skip
    opened = terms(data.next_observations, np.concatenate([data.actions[:, :3], -np.ones((len(z), 1))], 1))
    lines.append(_row("same states, gripper open (action[3] = -1)", opened, np.ones(len(z), bool), ""))
    runs = expert_episodes(n_expert)
    cat = {k: np.concatenate([r[k] for r in runs]) for k in runs[0]}
    e = terms(cat["next_observations"], cat["actions"])
    err_e = float(np.abs(e["reward"] - cat["rewards"]).max())
    e_hand = np.linalg.norm(cat["next_observations"][:, :3] - cat["next_observations"][:, 4:7], axis=1)
    for i, name in enumerate(PHASES):
        m = cat["phase"] == i
        if m.any():
            lines.append(_row(f"expert, {name}", e, m, f"{np.median(e_hand[m]):.3f} m from the lid, height "
                                                         f"{np.median(cat['next_observations'][m, 2]):.3f}"))  # fmt: skip
    shut = expert_episodes(n_expert, closed=True)
    c = terms(np.concatenate([r["next_observations"] for r in shut]), np.concatenate([r["actions"] for r in shut]))
    lines.append(_row("expert's moves, gripper shut throughout", c, np.ones(len(c["reward"]), bool), ""))
    lines += ["", f"expert: {n_expert} episodes (seeds 0-{n_expert - 1}), {_solved(runs)} solved, median "
                  f"{int(np.median([len(r['rewards']) for r in runs]))} steps; recomputed reward against the env's: "
                  f"largest difference {err_e:.2g}. With the gripper shut throughout: {_solved(shut)} solved",
              "", "SAC's states, the hand moved straight down:", "", descent(data)]  # fmt: skip
    return "\n".join(lines)


def descent(data: OfflineDataset, heights: tuple[float, ...] = (0.15, 0.10, 0.06, 0.04)) -> str:
    """The reward of the SAC policy's own states (every 10th) with the hand moved straight down to ``heights``
    above the lid's handle, the rest kept (its xy offset from the handle, the gripper command, the lid): what
    descending pays at the policy's precision, inside and outside the funnel's 2 cm cylinder, where the floor is 0."""
    obs, act = data.next_observations[::10].astype(np.float64), data.actions[::10]
    inside = np.linalg.norm(obs[:, :2] - obs[:, 4:6], axis=1) <= 0.02
    lines = [f"| hand above the handle (m) | reward | inside 2 cm ({inside.mean():.0%} of states) | outside | "
             "above_floor | in_place |", "|---|---|---|---|---|---|"]  # fmt: skip
    for h in (None, *heights):
        moved = obs.copy()
        if h is not None:
            moved[:, 2] = moved[:, 6] + 0.02 + h
        t = terms(moved, act)
        label = f"as played ({np.median(obs[:, 2] - obs[:, 6] - 0.02):.2f}, median)" if h is None else f"{h:.2f}"
        part = [f"{t['reward'][m].mean():.2f}" if m.any() else "-" for m in (inside, ~inside)]
        lines.append(f"| {label} | {t['reward'].mean():.2f} | {part[0]} | {part[1]} | {t['above_floor'].mean():.2f} | "
                     f"{t['in_place'].mean():.2f} |")
    return "\n".join(lines)


def _solved(runs: list[dict[str, np.ndarray]]) -> int:
    return sum(bool(r["successes"][-1]) for r in runs)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("path", type=Path, help="a box-close buffer (.npz) or a running collection's folder (.run.ckpt)")
    p.add_argument("--last", type=int, default=100, help="the buffer's last N episodes (100)")
    p.add_argument("--expert", type=int, default=20, help="scripted-expert episodes (20)")
    args = p.parse_args(argv)
    try:
        for name in ("last", "expert"):
            if getattr(args, name) < 1:
                raise DataError(f"must be a positive integer, got {getattr(args, name)}", field=f"--{name}")
        print(report(args.path, args.last, args.expert))
        return 0
    except (DataError, OSError) as exc:
        print(f"box_close_reward.py: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
