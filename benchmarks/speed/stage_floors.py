"""The main command's compute floor, stage by stage: how fast could it be on this machine, and what do the per-step
ratios that ``gemm_routes.py`` measures make of it?

    python benchmarks/speed/stage_floors.py                                   # the main command (iql.yml)
    python benchmarks/speed/stage_floors.py -conf zoo/hyperparams/iql_cpu_grid.yml   # the quick variant
    python benchmarks/speed/stage_floors.py --iql-ratio 1.46 --reward-ratio 1.7 --score-ratio 1.7
    python benchmarks/speed/stage_floors.py --sample            # and each stage's own step, timed here
    python benchmarks/speed/stage_floors.py --sample -params reward.update:fused score.update:fused

For each stage, from the resolved config of ``--env`` (the numbers the pipeline will use):

- score and reward models: gradient steps (epochs x ceil(pairs / batch), capped at ``max_steps``) x the matmul FLOPs
  of a step (forward, weight gradients, input gradients of all but the first layer), over the best 1024^3 fp32
  matmul rate measured here (torch or numpy, ``--threads`` threads): the floor ``gemm_routes.py`` uses;
- IQL: gradient steps x ``iql_throughput.iql_step_flops`` over the same rate;
- evaluation and dataset: MuJoCo steps x the seconds of one ``env.step`` with a random action, measured here in
  one process (no policy forward, no scripted policy: a floor), divided by the evaluation workers (the dataset:
  by ``data.n_jobs``).

Then each stage at a ratio to its floor (``--*-ratio``: the issue's targets by default, or what a benchmark measured)
and the sum. With ``--sample``, each stage's own code is also timed on a small sample (best of ``--repeats``) and
scaled to the config's size: an epoch of the score and reward ensembles (``RewardEnsemble.fit`` of 2 epochs minus 1
epoch, on 320 random pairs, with the config's ``update`` and ``precision``), 200 fused IQL steps, an evaluation of
``2 x workers`` episodes of an untrained policy on warm workers, and a scripted episode in one process (6 episodes
minus 2, over 4; divided by the workers the config's ``data.n_jobs`` gives, whose start is not counted). The sum is
an estimate of the command's wall time without imports, CUDA's augmentation and relabeling (seconds each), not a
measurement of it. Evaluation counts in full: with training on both cores, evaluation beside it takes cores from
it, so on 2 cores it can hide behind training only where training leaves a core idle. Nothing here is taken from
the docs.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks" / "speed"))

from gemm_routes import big_gemm_rate, cpu_name, reward_step_flops  # noqa: E402
from iql_throughput import iql_step_flops  # noqa: E402

EPISODE_STEPS = 500  # MetaWorld's episode length


def env_step_seconds(env_id: str, steps: int = 2_000) -> float:
    import sb3_pref  # noqa: F401  (registers the gym ids)
    from sb3_pref.envs import make_env

    env = make_env(env_id, seed=0)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, (steps, *env.action_space.shape)).astype(np.float32)
    t0 = time.perf_counter()
    for a in actions:
        _, _, terminated, truncated, _ = env.step(a)
        if terminated or truncated:
            env.reset()
    seconds = (time.perf_counter() - t0) / steps
    env.close()
    return seconds


def model_steps(section: dict, pairs: int) -> int:
    steps = section["n_epochs"] * math.ceil(pairs / section["batch_size"])
    return min(steps, section["max_steps"]) if section.get("max_steps") else steps


def stages(config: dict, obs_dim: int, act_dim: int, rate: float, step_s: float, n_eval_envs: int) -> list[tuple]:
    """(stage, work, floor seconds, kind of floor, units: steps or episodes) for the resolved ``config``."""
    length, labels = config["feedback"]["segment_length"], config["feedback"]["n_feedback"]
    features, out = obs_dim + act_dim, []
    score, reward, iql, ev = config["score"], config["reward"], config["iql"], config["eval"]
    for name, section, pairs in (("score", score, labels), ("reward", reward, labels + config["augmentation"]["n_pairs"])):
        n = model_steps(section, pairs)
        flops = n * reward_step_flops(section["n_members"], section["batch_size"], length, features, 256)
        out.append((name, f"{section['n_members']} models x {n:,} steps of {section['batch_size']} pairs", flops / rate,
                    "matmul", n))  # fmt: skip
    n = iql["n_timesteps"]
    out.append(("iql", f"{n:,} gradient steps", n * iql_step_flops(iql["batch_size"], obs_dim, act_dim) / rate, "matmul",
                n))  # fmt: skip
    n_evals = n // ev["eval_freq"] if ev["eval_freq"] and ev["eval_freq"] > 0 else 0
    episodes = n_evals * ev["eval_episodes"] + ev["final_eval_episodes"]
    out.append(("evaluation", f"{episodes:,} episodes on {n_eval_envs} workers",
                episodes * EPISODE_STEPS * step_s / n_eval_envs, "env.step", episodes))  # fmt: skip
    data_episodes = config["data"].get("n_episodes") or 300
    from sb3_pref.data.collect import _n_jobs  # the workers collect_dataset would start

    jobs = _n_jobs(config["data"].get("n_jobs"), data_episodes)
    out.append(("dataset", f"{data_episodes} episodes on {jobs} worker(s)", data_episodes * EPISODE_STEPS * step_s / jobs,
                "env.step", data_episodes / jobs))  # fmt: skip
    return out


def _best(fn, repeats: int) -> float:
    fn()  # warm-up: imports, allocations
    return min(fn() for _ in range(repeats))


def sample_seconds(config: dict, env_id: str, n_eval_envs: int, repeats: int) -> dict[str, float]:
    """Seconds per unit of each stage (a gradient step, an evaluation episode, a dataset episode), timed here."""
    import tempfile

    from precision_speed import synthetic_dataset, time_fit, time_iql

    import sb3_pref
    from sb3_pref import IQL, RewardEnsemble, ScriptedTeacher
    from sb3_pref.data.collect import collect_dataset
    from sb3_pref.evaluation import Evaluator

    length, out = config["feedback"]["segment_length"], {}
    ds = synthetic_dataset(n_episodes=20)
    prefs = ScriptedTeacher(segment_length=length).sample(ds, n_pairs=320, segment_length=length, seed=0)
    for name, kind in (("score", "exp"), ("reward", None)):
        section = config[name]
        kind = kind or {"mr-linear": "linear", "mr-exp": "exp"}.get(section.get("model", "mr-linear"), "linear")
        kw = {k: section[k] for k in ("learning_rate", "batch_size", "precision", "update") if k in section}

        def make(epochs, kind=kind, section=section, kw=kw):
            return RewardEnsemble(kind=kind, n_members=section["n_members"], n_epochs=epochs, random_state=0, **kw)

        steps = math.ceil(320 / section["batch_size"])
        out[name] = _best(lambda make=make: time_fit(make, prefs, 2), repeats) / steps
    keys = ("observations", "actions", "rewards", "next_observations", "terminals")
    iql = IQL("MlpPolicy", None, dataset={k: v for k, v in ds.get_dataset().items() if k in keys}, seed=0,
              device="cpu", precision=config["iql"].get("precision", "auto"))  # fmt: skip
    iql.learn(20, log_interval=0)
    out["iql"] = _best(lambda: time_iql(iql, 200), repeats)
    env = sb3_pref.make_env(env_id, seed=0)
    policy = IQL("MlpPolicy", env, seed=0, device="cpu")
    episodes = 2 * n_eval_envs
    with Evaluator(env.make_env_recipe, n_envs=n_eval_envs) as evaluator:
        def run() -> float:
            t0 = time.perf_counter()
            evaluator.evaluate(policy, episodes, seed=0)
            return (time.perf_counter() - t0) / episodes

        out["evaluation"] = _best(run, repeats)
    env.close()
    with tempfile.TemporaryDirectory() as tmp:
        def collect(n: int) -> float:
            t0 = time.perf_counter()
            collect_dataset(env_id, n_episodes=n, seed=0, n_jobs=1, out=Path(tmp) / f"d{n}.npz", force=True,
                            progress=False, verbose=False)  # fmt: skip
            return time.perf_counter() - t0

        out["dataset"] = (collect(6) - collect(2)) / 4  # the env's build and the file's writing cancel out
    return out


def main(argv: list[str] | None = None) -> int:
    from sb3_pref.zoo.hyperparams import apply_overrides, load_hyperparams

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="box-close")
    parser.add_argument("-conf", "--conf-file", default=None)
    parser.add_argument("-params", "--hyperparams", nargs="+", default=[], metavar="KEY:VALUE",
                        help="overrides, as the zoo's (e.g. reward.update:fused score.update:fused)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--n-eval-envs", type=int, default=2)
    parser.add_argument("--iql-ratio", type=float, default=1.25, help="IQL step / its floor (default: the target)")
    parser.add_argument("--reward-ratio", type=float, default=1.3, help="reward-model step / its floor (the target)")
    parser.add_argument("--score-ratio", type=float, default=None, help="score-model step / floor (default: as reward)")
    parser.add_argument("--sample", action="store_true", help="also time each stage's own step here and scale it")
    parser.add_argument("--repeats", type=int, default=3, help="--sample: timed repeats per stage (the best is kept)")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    config, origin = load_hyperparams("iql", args.env, args.conf_file)
    config = apply_overrides(config, args.hyperparams)
    origin += "".join(f" {item}" for item in args.hyperparams)
    rate = max(big_gemm_rate(seconds=3.0).values())
    step_s = env_step_seconds(args.env)
    ratios = {"score": args.score_ratio or args.reward_ratio, "reward": args.reward_ratio, "iql": args.iql_ratio}
    rows = stages(config, 39, 4, rate, step_s, args.n_eval_envs)
    print(f"CPU: {cpu_name()}, {args.threads} threads, load average {os.getloadavg()[0]:.2f}; config {origin}")
    print(f"1024^3 fp32 matmul {rate / 1e9:.1f} GFLOP/s; {args.env} env.step {step_s * 1e3:.3f} ms")
    sampled = sample_seconds(config, args.env, args.n_eval_envs, args.repeats) if args.sample else None
    head = "| stage | work | floor | x | at that ratio |" + (" timed here: per unit | estimate | x floor |" if sampled else "")
    print("\n" + head)
    print("|---" * (head.count("|") - 1) + "|")
    totals = [0.0, 0.0, 0.0]
    for name, work, floor, _kind, units in rows:
        ratio = ratios.get(name, 1.0)
        line = f"| {name} | {work} | {floor / 60:.1f} min | {ratio:g} | {floor * ratio / 60:.1f} min |"
        totals[0] += floor
        totals[1] += floor * ratio
        if sampled:
            estimate = units * sampled[name]
            totals[2] += estimate
            unit = "ms" if sampled[name] < 0.1 else "s"
            per = sampled[name] * (1e3 if unit == "ms" else 1)
            line += f" {per:.2f} {unit} | {estimate / 60:.1f} min | {estimate / floor:.2f} |"
        print(line)
    total = f"| total | | {totals[0] / 60:.1f} min | | {totals[1] / 60:.1f} min |"
    print(total + (f" | {totals[2] / 60:.1f} min | {totals[2] / totals[0]:.2f} |" if sampled else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
