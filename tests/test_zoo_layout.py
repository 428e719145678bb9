"""The rl-zoo run layout and flags: <env>/config.yml and <env>/args.yml as rl-zoo writes them, best_model.zip from
the in-training evaluation, --save-freq checkpoints, -tb TensorBoard logs, --env-kwargs, bare -params keys."""

from __future__ import annotations

import pytest
import yaml

from sb3_pref.commands import train as train_cmd
from sb3_pref.envs.point import make_point_dataset
from sb3_pref.zoo import hyperparams

TINY = ["feedback.segment_length:10", "score.n_epochs:1", "score.n_members:2", "reward.n_epochs:1",
        "augmentation.n_pairs:40", "augmentation.n_candidates:100", "augmentation.k_max:6", "final_eval_episodes:2",
        "log_interval:10"]  # fmt: skip


def test_rl_zoo_layout(tmp_path, monkeypatch, one_thread):
    monkeypatch.setenv("SB3_PREF_DATA", str(tmp_path / "cache"))
    dataset = make_point_dataset(40, seed=0).save(tmp_path / "point.npz")
    argv = ["--env", "point-reach", "--dataset", str(dataset), "-n", "40", "--eval-freq", "10", "--eval-episodes", "2",
            "--n-feedback", "30", "-f", str(tmp_path / "logs"), "--verbose", "0", "--save-freq", "20",
            "-tb", str(tmp_path / "tb"), "--env-kwargs", "max_episode_steps:30",
            "-params", *TINY, "learning_rate:lin_1e-3"]  # fmt: skip
    assert train_cmd.main(argv) == 0
    run = tmp_path / "logs" / "iql" / "point-reach_1"
    # rl-zoo's files: the algorithm's hyperparameters and the arguments, each sorted, in <env>/
    hyper = yaml.unsafe_load((run / "point-reach" / "config.yml").read_text())
    assert list(hyper) == sorted(hyper) and hyper["n_timesteps"] == 40 and hyper["learning_rate"] == "lin_1e-3"
    args = yaml.unsafe_load((run / "point-reach" / "args.yml").read_text())
    assert list(args) == sorted(args) and args["env"] == "point-reach" and args["save_freq"] == 20
    assert (run / "command.txt").exists() and (run / "config.yml").exists()  # ours beside them
    # best_model.zip from the evaluations, checkpoints every 20 steps
    assert (run / "best_model.zip").exists()
    assert sorted(p.name for p in run.glob("rl_model_*_steps.zip")) == ["rl_model_20_steps.zip", "rl_model_40_steps.zip"]
    assert list((tmp_path / "tb" / "point-reach" / "iql_1").glob("events.out.tfevents.*"))
    # --env-kwargs reached the evaluation env: 30-step episodes
    import numpy as np

    lengths = np.load(run / "evaluations.npz")["ep_lengths"]
    assert lengths.max() <= 30
    config = yaml.safe_load((run / "config.yml").read_text())
    assert config["env_kwargs"] == {"max_episode_steps": 30} and config["iql"]["learning_rate"] == "lin_1e-3"


def test_bad_save_freq_and_env_kwargs(tmp_path, capsys):
    base = ["--env", "point-reach", "-f", str(tmp_path / "logs"), "-n", "5"]
    assert train_cmd.main([*base, "--save-freq", "0"]) == 2
    assert "--save-freq must be a positive integer or -1 (none), got 0" in capsys.readouterr().err
    assert train_cmd.main([*base, "--env-kwargs", "max_episode_steps"]) == 2
    assert "--env-kwargs 'max_episode_steps' must look like key:value" in capsys.readouterr().err
    assert not (tmp_path / "logs").exists()


@pytest.mark.parametrize("item, section", [("learning_rate:1e-3", "iql"), ("beta:2.0", "iql"), ("z:2.0", "augmentation")])
def test_bare_params_go_to_the_algorithm_first(item, section):
    config, _ = hyperparams.load_hyperparams("iql", "point-reach")
    key, value = item.split(":")
    assert hyperparams.apply_overrides(config, [item])[section][key] == float(value)


def test_enjoy_and_benchmark_are_subcommands_and_scripts(tmp_path, capsys):
    import subprocess
    import sys
    from pathlib import Path

    from sb3_pref.commands.main import main

    argv = ["benchmark", "--envs", "point-reach", "--methods", "cuda", "gt", "--seeds", "0", "--out", str(tmp_path),
            "--dry-run"]  # fmt: skip
    assert main(argv) == 0
    *lines, estimate = capsys.readouterr().out.splitlines()
    assert len(lines) == 2 and all("-m sb3_pref.commands.train --algo iql" in line for line in lines)
    assert estimate == "[benchmark] no time estimate yet: cuda, gt have no finished run here to time"
    assert main(["enjoy", "--run", str(tmp_path / "missing")]) == 2
    root = Path(__file__).resolve().parents[1]
    for script in ("train", "enjoy", "benchmark"):  # rl-zoo's entry points still run
        out = subprocess.run([sys.executable, str(root / "zoo" / f"{script}.py"), "--help"], capture_output=True, text=True)
        assert out.returncode == 0 and "usage:" in out.stdout


def test_dataset_by_minari_id(tmp_path, monkeypatch, one_thread):
    pytest.importorskip("minari")
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    monkeypatch.setenv("SB3_PREF_DATA", str(tmp_path / "cache"))
    make_point_dataset(30, seed=0).to_minari("sb3pref/point-reach-v0")
    argv = ["--env", "point-reach", "--dataset", "minari:sb3pref/point-reach-v0", "-n", "10", "--eval-freq", "-1",
            "--n-feedback", "20", "-f", str(tmp_path / "logs"), "--verbose", "0", "-params", *TINY]  # fmt: skip
    assert train_cmd.main(argv) == 0
    config = yaml.safe_load((tmp_path / "logs" / "iql" / "point-reach_1" / "config.yml").read_text())
    assert config["dataset"] == "minari:sb3pref/point-reach-v0"
