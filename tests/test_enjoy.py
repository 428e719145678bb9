"""zoo/enjoy.py with rl-zoo's flags on a tiny point-reach run: -n (timesteps), --n-episodes, --load-best,
--load-checkpoint / --load-last-checkpoint, --stochastic, --no-render, and the videos it records.

The best model and the checkpoint are copies of the run's final model (made here: the training run writes them
only with evaluations / --save-freq). MetaWorld and DMControl videos need MuJoCo's offscreen rendering
(MUJOCO_GL=osmesa, libosmesa6); without it those tests skip with the reason.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "osmesa")  # before anything imports mujoco

import importlib.util
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from conftest import mujoco_render_problem

from sb3_pref.commands import train as train_cmd
from sb3_pref.commands.enjoy import main as enjoy_main
from sb3_pref.envs.point import make_point_dataset

ZOO = Path(__file__).resolve().parent.parent / "zoo"
TINY = [
    "feedback.segment_length:10", "score.n_epochs:1", "reward.n_epochs:1", "augmentation.n_pairs:150",
    "augmentation.n_candidates:150", "augmentation.k_max:6", "log_interval:15", "final_eval_episodes:2",
]  # fmt: skip


def _load_enjoy():
    return importlib.import_module("sb3_pref.zoo.enjoy")


enjoy = _load_enjoy()




@pytest.fixture(scope="module")
def run(tmp_path_factory, one_thread_module) -> Path:
    root = tmp_path_factory.mktemp("enjoy")
    dataset = make_point_dataset(40, seed=0).save(root / "point.npz")
    args = [
        "--env", "point-reach", "--dataset", str(dataset), "-n", "30", "--eval-freq", "15", "--eval-episodes", "1",
        "--n-feedback", "30", "--seed", "0", "-f", str(root / "logs"), "--verbose", "0", "-params", *TINY,
    ]  # fmt: skip
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("SB3_PREF_DATA", str(root / "data"))
        assert train_cmd.main(args) == 0
    folder = root / "logs" / "iql" / "point-reach_1"
    shutil.copy(folder / "point-reach.zip", folder / "best_model.zip")
    for step in (10, 20):
        shutil.copy(folder / "point-reach.zip", folder / f"rl_model_{step}_steps.zip")
    return folder


def _enjoy(capsys, *argv: str) -> dict:
    capsys.readouterr()
    assert enjoy_main(list(argv)) == 0
    return json.loads(capsys.readouterr().out.split("\nvideo:")[0])


def test_n_counts_timesteps_as_rl_zoo(run, capsys):
    out = _enjoy(capsys, "--run", str(run), "-n", "120", "--no-render")
    assert out["n_timesteps"] == 120
    unfinished = out["unfinished_episode"]["length"] if out["unfinished_episode"] else 0
    assert sum(out["episode_lengths"]) + unfinished == 120
    assert out["episode_seeds"] == list(range(len(out["episode_lengths"])))
    # The finished episodes are evaluate()'s episodes of the same seeds.
    ref = _enjoy(capsys, "--run", str(run), "--n-episodes", str(len(out["episode_lengths"])), "--no-render")
    assert ref["episode_lengths"] == out["episode_lengths"] and ref["episode_returns"] == pytest.approx(out["episode_returns"])
    # -n with --n-episodes stops at whichever comes first; too few steps for one episode reports none.
    both = _enjoy(capsys, "--run", str(run), "-n", "100000", "--n-episodes", "2", "--no-render")
    assert len(both["episode_lengths"]) == 2 and both["n_timesteps"] == sum(both["episode_lengths"])
    short = _enjoy(capsys, "--run", str(run), "-n", "1", "--no-render")
    assert short["n_timesteps"] == 1
    if not short["episode_lengths"]:
        assert short["success_rate"] is None and short["unfinished_episode"]["length"] == 1


def test_n_episodes_and_the_default(run, capsys):
    assert len(_enjoy(capsys, "--run", str(run), "--n-episodes", "3", "--no-render")["episode_lengths"]) == 3
    out = _enjoy(capsys, "--run", str(run), "--no-render")
    assert len(out["episode_lengths"]) == enjoy.DEFAULT_EPISODES and out["model"] == "final" and out["deterministic"]


def test_load_best_and_checkpoints(run, capsys):
    final = _enjoy(capsys, "--run", str(run), "--n-episodes", "2", "--no-render")
    best = _enjoy(capsys, "--run", str(run), "--n-episodes", "2", "--no-render", "--load-best")
    assert best["model"] == "best" and best["model_path"] == str(run / "best_model.zip")
    assert best["episode_returns"] == final["episode_returns"]  # a copy of the final model
    ckpt = _enjoy(capsys, "--run", str(run), "--n-episodes", "1", "--no-render", "--load-checkpoint", "20")
    assert ckpt["model"] == "step20" and ckpt["model_path"] == str(run / "rl_model_20_steps.zip")
    last = _enjoy(capsys, "--run", str(run), "--n-episodes", "1", "--no-render", "--load-last-checkpoint")
    assert last["model"] == "step20"
    capsys.readouterr()
    assert enjoy_main(["--run", str(run), "--no-render", "--load-checkpoint", "99"]) == 2
    assert "rl_model_99_steps.zip not found; checkpoints at steps [10, 20]" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # argparse: one model at a time
        enjoy_main(["--run", str(run), "--load-best", "--load-checkpoint", "20"])


def test_missing_best_model_and_bad_counts(run, tmp_path, capsys):
    bare = tmp_path / "bare"
    shutil.copytree(run, bare, ignore=shutil.ignore_patterns("best_model.zip", "rl_model_*"))
    capsys.readouterr()
    assert enjoy_main(["--run", str(bare), "--load-best", "--no-render"]) == 2
    assert "best_model.zip not found" in capsys.readouterr().err
    assert enjoy_main(["--run", str(bare), "--load-last-checkpoint", "--no-render"]) == 2
    assert "no checkpoint (rl_model_<N>_steps.zip)" in capsys.readouterr().err
    assert enjoy_main(["--run", str(run), "-n", "0", "--no-render"]) == 2
    assert "-n must be >= 1, got 0" in capsys.readouterr().err


def test_stochastic(run, capsys):
    out = _enjoy(capsys, "--run", str(run), "--n-episodes", "2", "--no-render", "--stochastic")
    assert out["deterministic"] is False and len(out["episode_lengths"]) == 2


def test_point_reach_video(run, capsys):
    capsys.readouterr()
    assert enjoy_main(["--run", str(run), "--n-episodes", "1", "--size", "64", "--max-frames", "30"]) == 0
    captured = capsys.readouterr()
    path = run / "videos" / "point-reach.gif"
    assert f"video: {path}" in captured.out and "no video" not in captured.err
    with Image.open(path) as gif:
        assert gif.size == (64, 64) and 2 <= gif.n_frames <= 30
    # The best model's video has its own name.
    assert enjoy_main(["--run", str(run), "--n-episodes", "1", "--load-best", "--size", "32", "--max-frames", "5"]) == 0
    assert (run / "videos" / "point-reach-best.gif").exists()


class Zeros:
    """A policy for the video tests: zero actions."""

    def __init__(self, act_dim: int):
        self.act_dim = act_dim

    def predict(self, obs, deterministic=True):
        return np.zeros(self.act_dim, dtype=np.float32), None


@pytest.mark.parametrize(("name", "act_dim"), [("walker-walk", 6), ("box-close", 4)])
def test_mujoco_videos(tmp_path, name, act_dim):
    if (problem := mujoco_render_problem()) is not None:
        pytest.skip(problem)
    path = enjoy.record_video(Zeros(act_dim), name, tmp_path / f"{name}.gif", max_frames=3, size=32)
    with Image.open(path) as gif:
        assert gif.size == (32, 32) and gif.n_frames == 3


# ---------------------------------------------------------------------- rl-zoo's other enjoy flags
@pytest.fixture(scope="module")
def kw_run(tmp_path_factory, one_thread_module) -> Path:
    """A run trained on point-reach episodes of exactly 20 steps (env_kwargs: no termination on success)."""
    root = tmp_path_factory.mktemp("enjoy_kw")
    dataset = make_point_dataset(40, seed=0).save(root / "point.npz")
    args = [
        "--env", "point-reach", "--dataset", str(dataset), "-n", "20", "--eval-freq", "10", "--eval-episodes", "2",
        "--n-feedback", "30", "--seed", "0", "-f", str(root / "logs"), "--verbose", "0",
        "--env-kwargs", "terminate_on_success:false", "max_episode_steps:20", "-params", *TINY,
    ]  # fmt: skip
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("SB3_PREF_DATA", str(root / "data"))
        assert train_cmd.main(args) == 0
    return root / "logs" / "iql" / "point-reach_1"


def _one_line_error(capsys, argv: list[str], main=enjoy_main) -> str:
    capsys.readouterr()
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err, err
    return err


def test_enjoy_plays_the_env_the_run_trained_on(kw_run, capsys):
    with np.load(kw_run / "evaluations.npz") as npz:
        trained = sorted(set(npz["ep_lengths"].ravel().tolist()))
    assert trained == [20]  # the training evaluations' episodes, with the run's env_kwargs
    out = _enjoy(capsys, "--run", str(kw_run), "--n-episodes", "3", "--no-render")
    assert out["episode_lengths"] == [20, 20, 20]
    assert out["env_kwargs"] == {"terminate_on_success": False, "max_episode_steps": 20}
    # -n too: 45 steps are two whole episodes and 5 steps of a third
    steps = _enjoy(capsys, "--run", str(kw_run), "-n", "45", "--no-render")
    assert steps["episode_lengths"] == [20, 20] and steps["unfinished_episode"]["length"] == 5


def test_env_kwargs_update_the_runs_own(kw_run, capsys):
    out = _enjoy(capsys, "--run", str(kw_run), "--n-episodes", "2", "--no-render", "--env-kwargs", "max_episode_steps:9")
    assert out["episode_lengths"] == [9, 9]
    assert out["env_kwargs"] == {"terminate_on_success": False, "max_episode_steps": 9}
    err = _one_line_error(capsys, ["--run", str(kw_run), "--no-render", "--env-kwargs", "colour:1"])
    assert err.startswith("zoo/enjoy.py: error: --env-kwargs {") and "unexpected keyword argument 'colour'" in err
    err = _one_line_error(capsys, ["--run", str(kw_run), "--no-render", "--env-kwargs", "max_episode_steps"])
    assert err == "zoo/enjoy.py: error: --env-kwargs 'max_episode_steps' must look like key:value (e.g. max_episode_steps:200)"


def test_deterministic_is_the_default(run, capsys):
    default = _enjoy(capsys, "--run", str(run), "--n-episodes", "2", "--no-render")
    explicit = _enjoy(capsys, "--run", str(run), "--n-episodes", "2", "--no-render", "--deterministic")
    assert explicit["deterministic"] is True and explicit["episode_returns"] == default["episode_returns"]
    err = _one_line_error(capsys, ["--run", str(run), "--no-render", "--deterministic", "--stochastic"])
    assert err == "zoo/enjoy.py: error: --stochastic and --deterministic contradict each other (deterministic is the default)"


def test_errors_name_the_command_that_was_run(run, capsys):
    from sb3_pref.commands.main import main as cli_main

    err = _one_line_error(capsys, ["enjoy", "--run", str(run), "--no-render", "-n", "0"], cli_main)
    assert err == "sb3-pref enjoy: error: -n must be >= 1, got 0"
    assert _one_line_error(capsys, ["--run", str(run), "-n", "0"]) == "zoo/enjoy.py: error: -n must be >= 1, got 0"
    err = _one_line_error(capsys, ["enjoy", "--run", str(run), "--norm-reward"], cli_main)
    assert err.startswith("sb3-pref enjoy: error: --norm-reward does not apply: no run is trained with VecNormalize")


def test_num_threads_reward_log_and_custom_objects(run, tmp_path, capsys):
    import pandas as pd
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(2)  # nothing runs before enjoy sets it back to 1
    try:
        out = _enjoy(capsys, "--run", str(run), "--n-episodes", "3", "--no-render", "--num-threads", "1",
                     "--reward-log", str(tmp_path / "rewards"))  # fmt: skip
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)
    log = tmp_path / "rewards" / "0.monitor.csv"
    assert json.loads(log.read_text().splitlines()[0][1:])["env_id"] == "point-reach"  # SB3 Monitor's header line
    rows = pd.read_csv(log, skiprows=1)
    assert rows["l"].tolist() == out["episode_lengths"] and rows["seed"].tolist() == [0, 1, 2]
    np.testing.assert_allclose(rows["r"], out["episode_returns"], atol=1e-5)
    assert rows["is_success"].tolist() == out["episode_successes"]
    # --custom-objects: the pickled schedules are replaced; the policy plays the same episodes
    custom = _enjoy(capsys, "--run", str(run), "--n-episodes", "3", "--no-render", "--custom-objects")
    assert custom["episode_returns"] == out["episode_returns"]
    model, _ = enjoy.load_run(run, custom_objects=True)
    assert model.lr_schedule(1.0) == 0.0
    assert _one_line_error(capsys, ["--run", str(run), "--num-threads", "0"]).endswith(
        "--num-threads must be a positive integer or -1 (torch's default), got 0"
    )


def test_progress_bar_and_gym_packages(run, tmp_path, monkeypatch, capsys):
    import gymnasium as gym

    (tmp_path / "flag_envs.py").write_text(
        "import gymnasium as gym\n"
        "gym.register(id='EnjoyFlagTest-v0', entry_point='sb3_pref.envs.point:PointReach', max_episode_steps=5)\n"
    )  # fmt: skip
    monkeypatch.syspath_prepend(str(tmp_path))
    capsys.readouterr()
    assert enjoy_main(["--run", str(run), "-n", "40", "--no-render", "-P", "--gym-packages", "flag_envs"]) == 0
    err = capsys.readouterr().err
    assert "40/40" in err  # tqdm's bar over the timesteps
    assert "EnjoyFlagTest-v0" in gym.registry
    gym.registry.pop("EnjoyFlagTest-v0")
    err = _one_line_error(capsys, ["--run", str(run), "--no-render", "--gym-packages", "no_such_module_xyz"])
    assert err.startswith("zoo/enjoy.py: error: field '--import': cannot import plugin module 'no_such_module_xyz'")


def test_exp_id(run, tmp_path, capsys):
    # -1: rl-zoo's "no run folder", the run's files directly in <folder>/<algo>
    flat = tmp_path / "flat"
    shutil.copytree(run, flat / "iql", ignore=shutil.ignore_patterns("videos"))
    out = _enjoy(capsys, "--env", "point-reach", "-f", str(flat), "--exp-id", "-1", "--n-episodes", "1", "--no-render")
    assert out["run"] == str(flat / "iql")
    err = _one_line_error(capsys, ["--env", "point-reach", "-f", str(run.parents[1]), "--exp-id", "-1"])
    assert err.endswith(f"--exp-id -1 reads the run from <folder>/<algo> itself, and {run.parent} has no config.yml")
    err = _one_line_error(capsys, ["--env", "point-reach", "-f", str(flat), "--exp-id", "-2"])
    assert err == "zoo/enjoy.py: error: --exp-id must be a run id >= 1, 0 (the latest) or -1 (no run folder), got -2"
    # -uuid folders (<env>_<id>_<uuid>) are found by their id
    logs = tmp_path / "logs" / "iql"
    shutil.copytree(run, logs / "point-reach_3_0c8a5d4e-1f2b-4c3d-9e8f-0a1b2c3d4e5f", ignore=shutil.ignore_patterns("videos"))
    shutil.copytree(run, logs / "point-reach_1", ignore=shutil.ignore_patterns("videos"))
    latest = _enjoy(capsys, "--env", "point-reach", "-f", str(tmp_path / "logs"), "--n-episodes", "1", "--no-render")
    assert latest["run"].endswith("point-reach_3_0c8a5d4e-1f2b-4c3d-9e8f-0a1b2c3d4e5f")
