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
