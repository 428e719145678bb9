"""Time a MetaWorld evaluation: today's sequential loop against the batched evaluator, in one run.

    python benchmarks/speed/eval_speed.py                        # 50 box-close episodes (500 steps each), in-process and
                                                           # 2 workers (both worker modes)
    python benchmarks/speed/eval_speed.py --episodes 10 --n-envs 2 3

The policy is an untrained IQL ``MlpPolicy`` (256-256 actor): an evaluation's cost is the env steps and one
policy forward per step, which do not depend on the weights (MetaWorld episodes always run 500 steps); trained
weights change only the arm's motion, so contact-heavy physics could make MuJoCo steps somewhat dearer.

Rows:

- ``sequential (old loop)``: the loop ``evaluate`` ran before batching, reimplemented here as the baseline: one env,
  ``model.predict`` on one observation per step, the first reset seeded;
- ``batched, in-process``: ``Evaluator(env, n_envs=1)``, all episodes side by side, one ``predict`` per time step;
- ``batched, N workers, episodes``: ``Evaluator(env, n_envs=N)`` (``worker_mode="episodes"``, the default): each
  worker plays a contiguous share of the episodes with its own copy of the policy (sent at every evaluation, in the
  warm time too), side by side in its slots, independently of the other workers;
- ``batched, N workers, lockstep``: ``worker_mode="steps"``: the workers step their env copies in lockstep, this
  process predicts every action (one message per worker per time step).

A batched evaluator builds one env copy per episode slot (8 per stepping process; MetaWorld: about 1.4 s each,
it samples its 50 MT1 tasks) and starts its workers once; ``cold`` includes that, ``warm`` is a second evaluation
with the same evaluator (the case of the evaluations during training, which reuse it). The batched rows must
agree exactly with each other (checked) since every episode keeps its own seed; they play other episodes than the
old loop, which seeded the first reset only. The rows go to ``benchmarks/results/speed/eval_speed.csv``
(``harness.py``; case ``<row> | cold`` or ``<row> | warm``).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from harness import Recorder, add_arguments


MODE_NAMES = {"episodes": "episodes", "steps": "lockstep"}


def old_sequential_loop(model, env, n_episodes: int, seed: int) -> list[float]:
    """``sb3_pref.evaluate`` before batching: the first reset seeded, later resets continue the env's RNG."""
    returns = []
    for ep in range(n_episodes):
        obs, _ = env.reset(seed=seed if ep == 0 else None)
        ret, done = 0.0, False
        while not done:
            action = model.predict(obs, deterministic=True)[0]
            obs, reward, terminated, truncated, _ = env.step(action)
            ret += float(reward)
            done = terminated or truncated
        returns.append(ret)
    return returns


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--env", default="box-close")
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--n-envs", type=int, nargs="+", default=[2], help="worker counts to time (besides in-process)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=None, help="torch threads of the main process (default: torch's)")
    p.add_argument("--modes", nargs="+", choices=list(MODE_NAMES), default=list(MODE_NAMES),
                   help="worker modes to time for each --n-envs")  # fmt: skip
    p.add_argument("--skip-old", action="store_true", help="do not time the old loop")
    p.add_argument("--skip-in-process", action="store_true", help="do not time the in-process batched evaluator")
    add_arguments(p)
    args = p.parse_args(argv)

    import torch

    import sb3_pref
    from sb3_pref import IQL
    from sb3_pref.evaluation import Evaluator

    if args.threads is not None:
        torch.set_num_threads(args.threads)
    env = sb3_pref.make_env(args.env, seed=args.seed)
    model = IQL("MlpPolicy", env, seed=args.seed, device="cpu")
    rec = Recorder.from_args("eval_speed", args, {"env": args.env, "episodes": args.episodes, "seed": args.seed})
    print(f"{args.env}: {args.episodes} episodes, untrained IQL MlpPolicy; {rec.header()}", flush=True)
    rows: list[tuple[str, float, float | None]] = []
    results: dict[str, dict] = {}
    if not args.skip_old:
        t0 = time.perf_counter()
        old_sequential_loop(model, env, args.episodes, args.seed)
        rows.append(("sequential (old loop)", time.perf_counter() - t0, None))
        rec.add("sequential (old loop) | cold", rows[-1][1], position=len(rec.measurements))
        print(f"  {rows[-1][0]}: {rows[-1][1]:.2f} s", flush=True)
    configs = [] if args.skip_in_process else [(1, "episodes")]
    configs += [(n, mode) for n in args.n_envs for mode in args.modes]
    for n_envs, mode in configs:
        name = "batched, in-process" if n_envs == 1 else f"batched, {n_envs} workers, " + MODE_NAMES[mode]
        t0 = time.perf_counter()
        with Evaluator(env.make_env_recipe, n_envs=n_envs, worker_mode=mode) as evaluator:
            cold = evaluator.evaluate(model, args.episodes, seed=args.seed)
            t1 = time.perf_counter()
            warm = evaluator.evaluate(model, args.episodes, seed=args.seed)
            t2 = time.perf_counter()
        if cold["episode_returns"] != warm["episode_returns"]:
            raise AssertionError(f"{name}: two evaluations with the same seeds differ")
        results[name] = warm
        rows.append((name, t1 - t0, t2 - t1))
        rec.add(f"{name} | cold", t1 - t0, position=len(rec.measurements))
        rec.add(f"{name} | warm", t2 - t1, position=len(rec.measurements))
        print(f"  {name}: cold {rows[-1][1]:.2f} s, warm {rows[-1][2]:.2f} s", flush=True)
    names = list(results)
    for name in names[1:]:
        for key in ("episode_returns", "episode_lengths", "episode_successes"):
            if results[name][key] != results[names[0]][key]:
                raise AssertionError(f"{name} and {names[0]} differ in {key}")
    if len(names) > 1:
        print(f"batched rows agree exactly ({', '.join(names)})")
    base = rows[0][1] if not args.skip_old else None
    print("\n| path | cold s | warm s | old loop / cold | old loop / warm |\n|---|---|---|---|---|")
    for name, cold_s, warm_s in rows:
        ratio_cold = f"{base / cold_s:.2f}x" if base else "-"
        ratio_warm = f"{base / warm_s:.2f}x" if base and warm_s else "-"
        warm_text = f"{warm_s:.2f}" if warm_s is not None else "-"
        print(f"| {name} | {cold_s:.2f} | {warm_text} | {ratio_cold if warm_s else '1.00x'} | {ratio_warm} |")
    env.close()
    rec.write()
    return 0


if __name__ == "__main__":
    sys.exit(main())
