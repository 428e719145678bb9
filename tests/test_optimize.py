"""``sb3-pref train -optimize``: a 3-trial Optuna study on point-reach, its best config fed back with -conf, and a
second process continuing the same study through shared storage."""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest
import yaml

optuna = pytest.importorskip("optuna")

from sb3_pref.commands import train as train_cmd  # noqa: E402
from sb3_pref.envs.point import make_point_dataset  # noqa: E402
from sb3_pref.zoo import hyperparams  # noqa: E402
from sb3_pref.zoo import optimize as opt  # noqa: E402
from sb3_pref.zoo.optimize import SEARCH_SPACE, Param, applicable  # noqa: E402

TINY = ["feedback.segment_length:10", "score.n_epochs:1", "score.n_members:2", "augmentation.n_candidates:100",
        "final_eval_episodes:2", "log_interval:10"]  # fmt: skip


def test_three_trial_study(tmp_path, monkeypatch, one_thread):
    monkeypatch.setenv("SB3_PREF_DATA", str(tmp_path / "cache"))
    # The real space's keys with tiny-data ranges (its pair budgets and epochs would take minutes per trial here).
    small = {"augmentation.n_pairs": Param("augmentation.n_pairs", "categorical", choices=(40, 80)),
             "reward.n_epochs": Param("reward.n_epochs", "categorical", choices=(1, 2))}  # fmt: skip
    monkeypatch.setattr(opt, "SEARCH_SPACE", tuple(small.get(p.key, p) for p in SEARCH_SPACE))
    dataset = make_point_dataset(40, seed=0).save(tmp_path / "point.npz")
    storage = f"sqlite:///{tmp_path / 'study.db'}"
    argv = ["--env", "point-reach", "--dataset", str(dataset), "-n", "40", "--eval-freq", "20", "--eval-episodes", "2",
            "--n-feedback", "30", "-f", str(tmp_path / "logs"), "--verbose", "0", "-optimize", "--n-trials", "3",
            "--sampler", "random", "--pruner", "median", "--n-startup-trials", "1", "--storage", storage,
            "--study-name", "s", "-params", *TINY, "reward.n_epochs:1"]  # fmt: skip
    assert train_cmd.main(argv) == 0
    folder = tmp_path / "logs" / "iql" / "point-reach_optimize"
    summary = json.loads((folder / "study.json").read_text())
    assert summary["n_trials"] == 3 and summary["n_complete"] + summary["n_pruned"] == 3
    study = optuna.load_study(study_name="s", storage=storage)
    assert len(study.trials) == 3
    # Every trial searched the whole space: CUDA's z, k_max, n_pairs, the reward epochs, IQL's beta/expectile/lr.
    assert set(study.trials[0].params) == {
        "augmentation.z", "augmentation.k_max", "augmentation.n_pairs", "reward.n_epochs", "iql.beta", "iql.expectile",
        "iql.learning_rate",
    }  # fmt: skip
    # The trial's value was the config it ran with (the -params override beat the fixed reward.n_epochs:1).
    best = yaml.safe_load((folder / "best.yml").read_text())
    params = summary["best_params"]
    assert best["augmentation"]["z"] == pytest.approx(params["augmentation.z"])
    assert best["iql"]["beta"] == pytest.approx(params["iql.beta"]) and best["reward"]["n_epochs"] == params["reward.n_epochs"]
    # -conf takes the best config back: one plain run with the tuned values.
    again = ["--env", "point-reach", "-conf", str(folder / "best.yml"), "-f", str(tmp_path / "best"), "--verbose", "0"]
    assert train_cmd.main(again) == 0
    run = next((tmp_path / "best" / "iql").glob("point-reach_*"))
    assert yaml.safe_load((run / "config.yml").read_text())["iql"]["expectile"] == pytest.approx(params["iql.expectile"])
    # rl-zoo's two plots of the study, saved next to study.json
    assert (folder / "optimization_history.png").stat().st_size > 0 and (folder / "param_importances.png").exists()
    # A second process on the same storage continues the study (Optuna's distributed mode).
    assert train_cmd.main([*argv[: argv.index("--n-trials") + 1], "1", *argv[argv.index("--n-trials") + 2 :]]) == 0
    assert len(optuna.load_study(study_name="s", storage=storage).trials) == 4
    # --max-total-trials counts the whole study: 4 trials exist, so one more runs despite --n-trials 3
    more = ["--max-total-trials", "5", "--pruner", "halving", "--no-optim-plots", "--optimization-log-path",
            str(tmp_path / "trials"), "--n-evaluations", "1"]  # fmt: skip
    for png in folder.glob("*.png"):
        png.unlink()
    assert train_cmd.main([*argv, *more]) == 0
    study = optuna.load_study(study_name="s", storage=storage)
    assert len(study.trials) == 5 and not list(folder.glob("*.png"))
    (trial,) = (tmp_path / "trials").iterdir()
    assert trial.name == "trial_4"
    with np.load(next((trial / "iql").glob("point-reach_*")) / "evaluations.npz") as npz:
        assert npz["timesteps"].tolist() == [40]  # --n-evaluations 1: every 40 // 1 steps instead of --eval-freq 20
    assert train_cmd.main([*argv, *more]) == 0  # the study is full: no trial runs
    assert len(optuna.load_study(study_name="s", storage=storage).trials) == 5
    # --trial-id: one plain run with a stored trial's values
    plain = ["--env", "point-reach", "--dataset", str(dataset), "-n", "10", "--eval-freq", "-1", "--n-feedback", "30",
             "-f", str(tmp_path / "from_trial"), "--verbose", "0", "--storage", storage, "--study-name", "s",
             "--trial-id", "2", "-params", *TINY]  # fmt: skip
    assert train_cmd.main(plain) == 0
    config = yaml.safe_load((tmp_path / "from_trial" / "iql" / "point-reach_1" / "config.yml").read_text())
    assert config["iql"]["beta"] == pytest.approx(study.trials[2].params["iql.beta"])
    assert config["augmentation"]["z"] == pytest.approx(study.trials[2].params["augmentation.z"])


def test_sampler_auto_needs_optunahub(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "optunahub", None)  # as if it were not installed
    argv = ["--env", "point-reach", "-f", str(tmp_path / "logs"), "-optimize", "--sampler", "auto", "--verbose", "0"]
    assert train_cmd.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err == "zoo/train.py: error: --sampler auto is OptunaHub's AutoSampler (as in rl-zoo): pip install optunahub"
    assert not (tmp_path / "logs").exists()


def test_trial_id_needs_a_study(tmp_path, capsys):
    argv = ["--env", "point-reach", "-f", str(tmp_path / "logs"), "--trial-id", "0", "--verbose", "0"]
    assert train_cmd.main(argv) == 2
    assert capsys.readouterr().err.strip() == (
        "zoo/train.py: error: --trial-id needs --storage and --study-name (the study that holds the trial)"
    )
    storage = f"sqlite:///{tmp_path / 'empty.db'}"
    optuna.create_study(study_name="e", storage=storage)
    assert train_cmd.main([*argv, "--storage", storage, "--study-name", "e"]) == 2
    assert capsys.readouterr().err.strip() == "zoo/train.py: error: field '--trial-id': study 'e' has no trial 0 (no trials)"


def test_make_pruner_follows_rl_zoo():
    halving = opt.make_pruner("halving", 3, 20)
    assert isinstance(halving, optuna.pruners.SuccessiveHalvingPruner)
    assert (halving._min_resource, halving._reduction_factor, halving._min_early_stopping_rate) == (20, 4, 0)
    assert isinstance(opt.make_sampler("tpe", 3, 0), optuna.samplers.TPESampler)


def test_search_space_follows_the_method():
    args = train_cmd.build_parser().parse_args(["--algo", "ipl", "--env", "point-reach", "--augment", "none"])
    config, _ = hyperparams.resolve_config(args)
    names = [name for name, _ in applicable(SEARCH_SPACE, config)]
    assert names == ["ipl.beta", "ipl.expectile", "ipl.learning_rate"]  # no augmenter, no reward model
