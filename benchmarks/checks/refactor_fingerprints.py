"""Hashes of what a seed produces end to end (labels, augmented pairs, reward-model weights, IQL weights), to check
that a refactor leaves results unchanged.

    python benchmarks/checks/refactor_fingerprints.py --check tests/data/refactor_fingerprints.json \
        --point-dataset tests/data/fingerprint_point_reach.npz      # compare (the golden point-reach set is on it)
    python benchmarks/checks/refactor_fingerprints.py --out tests/data/refactor_fingerprints.json   # record anew
    python benchmarks/checks/refactor_fingerprints.py --check tests/data/refactor_fingerprints.json --cases point-reach
    python benchmarks/checks/refactor_fingerprints.py --out tests/data/refactor_fingerprints.json \
        --point-dataset tests/data/fingerprint_point_reach.npz      # a new CPU kind, on the test's dataset

tests/test_fingerprints.py checks the point-reach cases against the same golden file on every test run; this script
also runs the box-close case (minutes on a small CPU).

Cases: point-reach (tiny budget) and box-close (30 scripted episodes, 100 labels, 20 epochs, 300 IQL steps), each
through ``make_pref_env`` + ``IQL`` with CUDA, and point-reach through ``sb3-pref train`` (the zoo CLI). fp32
throughout, so the hashes do not depend on whether the CPU has bf16 units, and on the ``mkl`` GEMM route
(``SB3_PREF_GEMM=mkl``, sb3_pref/gemm.py), so they do not depend on which route ``auto`` picks on the machine.

fp32 bytes still depend on the CPU kind: MKL (torch's BLAS on a CPU) takes other code paths on Intel and AMD CPUs and
by instruction set, so the golden file keeps one set of hashes per kind (``cpu_kind()``: the CPU vendor and torch's
kernel capability, e.g. ``AuthenticAMD AVX2``). ``--check`` compares with this machine's kind; ``--out`` records
under it, the other kinds' sets kept. On a kind without a set, record one at a commit whose results are trusted,
then check the change against it.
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


def cpu_kind() -> str:
    """The kind of CPU whose fp32 bytes this process computes: its vendor (``vendor_id`` in /proc/cpuinfo) and the
    kernel capability torch dispatches to, plus MKL's reproducibility branch where ``MKL_CBWR`` is set."""
    import torch

    from sb3_pref.precision import cpu_vendor

    kind = f"{cpu_vendor() or 'unknown'} {torch.backends.cpu.get_cpu_capability()}"
    return f"{kind} MKL_CBWR={os.environ['MKL_CBWR']}" if os.environ.get("MKL_CBWR") else kind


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
    from sb3_pref.commands.train import main

    argv = [
        "--algo", "iql", "--env", "point-reach", "--dataset", str(dataset_path), "-f", str(folder), "-n", "200",
        "--eval-freq", "-1", "--n-feedback", "60", "--precision", "fp32", "--no-cache", "--verbose", "0",
        "--n-eval-envs", "1",
        "-params", "score.n_epochs:5", "reward.n_epochs:5", "score.n_members:3", "augmentation.n_pairs:300",
        "augmentation.n_candidates:600", "iql.batch_size:64", "eval.final_eval_episodes:3",
        # the defaults the golden hashes were recorded with, before point-reach had its own iql.yml entry
        "feedback.segment_length:25", "augmentation.k_max:20", "iql.policy_kwargs:dict(net_arch=[256, 256])",
        "iql.log_interval:1000", "eval.eval_episodes:50",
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


def point_reach(tmp: Path, dataset: Path | None = None) -> dict[str, dict[str, str]]:
    """The point-reach cases: the dataset (40 episodes of SAC, about a minute of CPU), the API pipeline and the zoo
    CLI (seconds each). With ``dataset``, that file stands in for the collection (tests/data holds the one this
    collection writes, so the test skips the SAC run; its hash is checked like the collection's)."""
    from sb3_pref import OfflineDataset, collect_dataset

    if dataset is None:
        point = collect_dataset("point-reach", n_episodes=40, seed=0, verbose=False, progress=False)
        path = tmp / "point.npz"
        point.save(path)
    else:
        path, point = Path(dataset), OfflineDataset.load(dataset)
    return {
        "dataset_point_reach": {"arrays": _hash_arrays(point.observations, point.actions, point.rewards)},
        "api_point_reach": api_case("point-reach", point, n_feedback=60, epochs=5, n_steps=200),
        "cli_point_reach": cli_case(path, tmp / "logs"),
    }


def box_close(tmp: Path) -> dict[str, dict[str, str]]:
    """The box-close cases: 30 scripted MetaWorld episodes through the API pipeline (minutes)."""
    from sb3_pref import collect_dataset

    box = collect_dataset("box-close", n_episodes=30, seed=0, verbose=False, progress=False)
    return {
        "dataset_box_close": {"arrays": _hash_arrays(box.observations, box.actions, box.rewards)},
        "api_box_close": api_case("box-close", box, n_feedback=100, epochs=20, n_steps=300),
    }


CASES = {"point-reach": point_reach, "box-close": box_close}


def fingerprints(cases: tuple[str, ...] = tuple(CASES), point_dataset: Path | None = None) -> dict[str, dict[str, str]]:
    """The hashes of ``cases`` (keys of ``CASES``), each computed with an empty data cache and one torch thread;
    ``point_dataset`` stands in for point-reach's SAC collection."""
    import torch

    torch.set_num_threads(1)
    out: dict[str, dict[str, str]] = {}
    previous = os.environ.get("SB3_PREF_DATA")
    with tempfile.TemporaryDirectory() as tmp:
        os.environ["SB3_PREF_DATA"] = tmp  # no shared cache: every stage runs
        try:
            for case in cases:
                kw = {"dataset": point_dataset} if case == "point-reach" and point_dataset is not None else {}
                out.update(CASES[case](Path(tmp), **kw))
        finally:
            if previous is None:
                os.environ.pop("SB3_PREF_DATA", None)
            else:
                os.environ["SB3_PREF_DATA"] = previous
    return out


def differences(got: dict[str, dict[str, str]], want: dict[str, dict[str, str]]) -> list[str]:
    """``case.key: recorded -> now`` for every hash of ``got`` that ``want`` records otherwise (or not at all)."""
    return [f"{case}.{k}: {want.get(case, {}).get(k)} -> {v}" for case, d in got.items() for k, v in d.items()
            if want.get(case, {}).get(k) != v]  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=None, help="record the fingerprints here (other cases kept)")
    p.add_argument("--check", type=Path, default=None, help="compare with fingerprints recorded earlier")
    p.add_argument("--cases", nargs="+", choices=list(CASES), default=list(CASES), help="which cases to run")
    p.add_argument("--point-dataset", type=Path, default=None,
                   help="point-reach's dataset from this file instead of its SAC collection (the test's: "
                        "tests/data/fingerprint_point_reach.npz, which a CPU kind other than its own cannot collect)")
    args = p.parse_args(argv)
    kind, want = cpu_kind(), None
    if args.check is not None:  # read before minutes of work
        try:
            recorded = json.loads(args.check.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            print(f"refactor_fingerprints.py: error: --check {args.check}: {exc}", file=sys.stderr)
            return 2
        if kind not in recorded:
            print(f"refactor_fingerprints.py: error: --check {args.check} holds no hashes for this CPU kind ({kind}; "
                  f"it has {', '.join(recorded) or 'none'}): record them with --out at a trusted commit first",
                  file=sys.stderr)  # fmt: skip
            return 2
        want = recorded[kind]
    got = fingerprints(tuple(args.cases), args.point_dataset)
    print(f"CPU kind: {kind}")
    print(json.dumps(got, indent=2))
    if args.out is not None:  # the cases run replace theirs; the kind's other cases and the other kinds stay
        from sb3_pref.utils import atomic_path

        recorded = json.loads(args.out.read_text()) if args.out.exists() else {}
        with atomic_path(args.out) as tmp:
            tmp.write_text(json.dumps({**recorded, kind: {**recorded.get(kind, {}), **got}}, indent=2) + "\n")
    if want is not None:
        diff = differences(got, want)
        print("identical" if not diff else "DIFFERENT:\n  " + "\n  ".join(diff))
        return 1 if diff else 0
    return 0


if __name__ == "__main__":
    sys.exit(main())
