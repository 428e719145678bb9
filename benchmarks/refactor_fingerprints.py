"""Hashes of what a seed produces end to end (labels, augmented pairs, reward-model weights, IQL weights), to check
that a refactor leaves results unchanged.

    python benchmarks/refactor_fingerprints.py --out benchmarks/results/refactor_fingerprints.json   # record
    python benchmarks/refactor_fingerprints.py --check benchmarks/results/refactor_fingerprints.json # compare

Cases: point-reach (tiny budget) and box-close (30 scripted episodes, 100 labels, 20 epochs, 300 IQL steps), each
through ``make_pref_env`` + ``IQL`` with CUDA, and point-reach through ``sb3-pref train`` (the zoo CLI). fp32
throughout, so the hashes do not depend on whether the CPU has bf16 units, and on the ``mkl`` GEMM route
(``SB3_PREF_GEMM=mkl``, sb3_pref/gemm.py), so they do not depend on which route ``auto`` picks on the machine.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np


def _hash_arrays(*arrays: Any) -> str:
    h = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(np.asarray(a))
        h.update(f"{a.dtype}{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()[:16]


def _hash_prefs(prefs: Any) -> str:
    names = ("episode_1", "start_1", "length_1", "episode_2", "start_2", "length_2", "mu")
    return _hash_arrays(*(getattr(prefs, n) for n in names))


def _hash_state(module: Any) -> str:
    return _hash_arrays(*(v.detach().cpu().numpy() for _, v in sorted(module.state_dict().items())))


def _hash_model(model: Any) -> str:
    """Reward-model weights, whichever attribute holds the torch module."""
    for attr in ("net_", "model_", "network_"):
        net = getattr(model, attr, None)
        if net is not None and hasattr(net, "state_dict"):
            return _hash_state(net)
    raise AttributeError(f"no fitted network on {type(model).__name__}")


def api_case(env_name: str, dataset: Any, n_feedback: int, epochs: int, n_steps: int) -> dict[str, str]:
    from sb3_pref import IQL, make_pref_env

    model_kw = {"n_epochs": epochs, "precision": "fp32"}
    env = make_pref_env(
        env_name, dataset=dataset, augment="cuda", reward="mr-linear", seed=0, n_feedback=n_feedback,
        score_kwargs={**model_kw, "n_members": 3}, reward_kwargs=model_kw,
        augment_kwargs={"n_pairs": 500, "n_candidates": 1000}, cache=False, verbose=0,
    )  # fmt: skip
    result = env.get_wrapper_attr("pipeline")
    model = IQL("MlpPolicy", env, seed=0, n_steps=n_steps, precision="fp32", batch_size=64, verbose=0)
    model.learn(n_steps)
    return {
        "labels": _hash_prefs(result.preferences),
        "augmented": _hash_prefs(result.augmented),
        "score_model": _hash_model(result.score_model),
        "reward_model": _hash_model(result.reward_model),
        "rewards": _hash_arrays(result.rewards),
        "iql": _hash_state(model.policy),
    }


def cli_case(dataset_path: Path, folder: Path) -> dict[str, str]:
    from stable_baselines3.common.save_util import load_from_zip_file

    from sb3_pref import OfflineDataset, PreferenceDataset
    from sb3_pref.reward.ensemble import RewardEnsemble
    from sb3_pref.zoo_cli import main

    argv = [
        "--algo", "iql", "--env", "point-reach", "--dataset", str(dataset_path), "-f", str(folder), "-n", "200",
        "--eval-freq", "-1", "--n-feedback", "60", "--precision", "fp32", "--no-cache", "--verbose", "0",
        "--n-eval-envs", "1",
        "-params", "score.n_epochs:5", "reward.n_epochs:5", "score.n_members:3", "augmentation.n_pairs:300",
        "augmentation.n_candidates:600", "iql.batch_size:64", "eval.final_eval_episodes:3",
    ]  # fmt: skip
    if main(argv) != 0:
        raise SystemExit("zoo CLI run failed")
    run = next((folder / "iql").glob("point-reach_*"))
    ds = OfflineDataset.load(dataset_path)
    _, params, _ = load_from_zip_file(run / "point-reach.zip")
    policy = params["policy"]
    return {
        "labels": _hash_prefs(PreferenceDataset.load(run / "feedback.csv", ds)),
        "augmented": _hash_prefs(PreferenceDataset.load(run / "augmented_preferences.csv", ds)),
        "reward_model": _hash_model(RewardEnsemble.load(run / "reward_model.pt")),
        "iql": _hash_arrays(*(v.numpy() for _, v in sorted(policy.items()))),
        "summary_success_rate": str(json.loads((run / "summary.json").read_text())["success_rate"]),
    }


def fingerprints() -> dict[str, dict[str, str]]:
    import torch

    from sb3_pref import collect_dataset

    torch.set_num_threads(1)
    out: dict[str, dict[str, str]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        os.environ["SB3_PREF_DATA"] = tmp  # no shared cache: every stage runs
        point = collect_dataset("point-reach", n_episodes=40, seed=0, verbose=False, progress=False)
        path = Path(tmp) / "point.npz"
        point.save(path)
        out["dataset_point_reach"] = {"arrays": _hash_arrays(point.observations, point.actions, point.rewards)}
        out["api_point_reach"] = api_case("point-reach", point, n_feedback=60, epochs=5, n_steps=200)
        out["cli_point_reach"] = cli_case(path, Path(tmp) / "logs")
        box = collect_dataset("box-close", n_episodes=30, seed=0, verbose=False, progress=False)
        out["dataset_box_close"] = {"arrays": _hash_arrays(box.observations, box.actions, box.rewards)}
        out["api_box_close"] = api_case("box-close", box, n_feedback=100, epochs=20, n_steps=300)
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=None, help="write the fingerprints here")
    p.add_argument("--check", type=Path, default=None, help="compare with fingerprints recorded earlier")
    args = p.parse_args(argv)
    os.environ["SB3_PREF_GEMM"] = "mkl"  # the route the recorded hashes were made on (before routes existed)
    got = fingerprints()
    print(json.dumps(got, indent=2))
    if args.out is not None:
        args.out.write_text(json.dumps(got, indent=2) + "\n")
    if args.check is not None:
        want = json.loads(args.check.read_text())
        diff = [f"{case}.{k}: {want[case].get(k)} -> {v}" for case, d in got.items() for k, v in d.items()
                if want.get(case, {}).get(k) != v]  # fmt: skip
        print("identical" if not diff else "DIFFERENT:\n  " + "\n  ".join(diff))
        return 1 if diff else 0
    return 0


if __name__ == "__main__":
    sys.exit(main())
