"""The typed pipeline config: every bad value fails before any stage runs, naming section.key; config.yml is the
complete resolved config, and feeding it back with -conf reproduces the run."""

from __future__ import annotations

import hashlib
from pathlib import Path

import pytest
import torch
import yaml

from sb3_pref.commands import train as train_cmd
from sb3_pref.envs.point import make_point_dataset
from sb3_pref.pipeline import PipelineConfig
from sb3_pref.pipeline.config import ConfigError, from_kwargs
from sb3_pref.zoo import hyperparams
from sb3_pref.zoo.config import LinearSchedule, RunConfig

SEG = 10
TINY = ["feedback.segment_length:10", "score.n_epochs:1", "score.n_members:2", "reward.n_epochs:1",
        "augmentation.n_pairs:40", "augmentation.n_candidates:100", "augmentation.k_max:6", "final_eval_episodes:1",
        "log_interval:10"]  # fmt: skip


@pytest.fixture(scope="module")
def dataset_file(tmp_path_factory):
    return make_point_dataset(40, seed=0).save(tmp_path_factory.mktemp("config_data") / "point.npz")


def args_for(dataset: Path, logs: Path, *extra: str, params: tuple[str, ...] = ()) -> list[str]:
    """Tiny-run flags; a flag gives way to a -params value for the same key (flags win over -params)."""
    flags = {"-n": ("20", "iql.n_timesteps"), "--n-feedback": ("30", "feedback.n_feedback")}
    own = [x for flag, (value, key) in flags.items() if not any(p.startswith(key) for p in params) for x in (flag, value)]
    return ["--env", "point-reach", "--dataset", str(dataset), *own, "--eval-freq", "-1", "-f", str(logs),
            "--verbose", "1", *extra, "-params", *TINY, *params]  # fmt: skip


@pytest.mark.parametrize(
    "extra, params, message",
    [
        ((), ("iql.n_timesteps:abc",), r"iql\.n_timesteps must be int, got 'abc'"),
        (("-n", "0"), (), r"iql\.n_timesteps must be a positive integer, got 0"),
        ((), ("iql.learning_rate:-1",), r"iql\.learning_rate must be a positive number or lin_<value>, got -1"),
        ((), ("iql.learning_rate:lin_x",), r"iql\.learning_rate 'lin_x': lin_<value> needs a positive number"),
        ((), ("iql.batch_size:0",), r"iql\.batch_size must be a positive integer, got 0"),
        ((), ("score.learning_rate:-1",), r"score\.learning_rate must be positive, got -1"),
        ((), ("augmentation.z:nan",), r"augmentation\.z must be a finite number, got nan"),
        ((), ("augmentation.tau:2",), r"augmentation\.tau must lie in \[0, 1\], got 2"),
        ((), ("reward.normalize:true",), r"unknown reward\.normalize True; choose one of null, minmax"),
        ((), ("normalize:true",), r"unknown reward\.normalize True"),
        ((), ("feedback.n_feedback:0",), r"feedback\.n_feedback must be a positive integer, got 0"),
        ((), ("feedback.teacher.noise:1",), r"unknown hyperparameter feedback\.teacher\.noise"),
        ((), ("score.n_member:3",), r"unknown hyperparameter score\.n_member; did you mean 'n_members'\?"),
        ((), ("iql.policy_kwargs:dict(net_arch=[64,",), r"iql\.policy_kwargs .* cannot be parsed \(\S+ was never closed\)"),
        (("--device", "tpu9"), (), r"unknown --device 'tpu9'; choose auto, cpu, cuda, cuda:N or mps"),
        ((), ("data.foo:1",), r"unknown hyperparameter data\.foo for source 'scripted' \(it takes jitter, power, bias, novice, chunk, "
         r"noise_min, noise_max, correlation\)"),
        ((), ("data.source:scriptd",), r"unknown data\.source 'scriptd' \(did you mean 'scripted'\?\)"),
        (("--augment", "cdua"), (), r"unknown augmentation\.method 'cdua' \(did you mean 'cuda'\?\)"),
        (("--reward", "mr-lin"), (), r"unknown reward\.model 'mr-lin' \(did you mean 'mr-linear'\?\)"),
    ],
)
def test_bad_config_fails_before_any_stage(dataset_file, tmp_path, capsys, extra, params, message):
    import re

    assert train_cmd.main(args_for(dataset_file, tmp_path / "logs", *extra, params=params)) == 2
    captured = capsys.readouterr()
    assert re.search(message, captured.err), captured.err
    assert "Traceback" not in captured.err and "[sb3-pref]" not in captured.out  # no stage started
    assert not (tmp_path / "logs").exists()


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")
def test_cuda_device_without_cuda_fails_first(dataset_file, tmp_path, capsys):
    assert train_cmd.main(args_for(dataset_file, tmp_path / "logs", "--device", "cuda")) == 2
    assert "--device 'cuda': CUDA is not available on this machine" in capsys.readouterr().err


def test_api_checks_the_same_way():
    with pytest.raises(ConfigError, match=r"augmentation\.n_pairs must be a positive integer, got -1"):
        from_kwargs("point-reach", augment_kwargs={"n_pairs": -1})
    with pytest.raises(ConfigError, match=r"unknown hyperparameter score\.n_epoch; did you mean 'n_epochs'\?"):
        from_kwargs("point-reach", score_kwargs={"n_epoch": 3})
    config = from_kwargs("point-reach", augment="confidence", augment_kwargs={"tau": 0.99, "z": 2.0})
    assert config.ignored == {"augmentation.z": "not an argument of confidence"}
    assert PipelineConfig.from_dict("point-reach", config.to_dict()).validate().to_dict() == config.to_dict()


def test_lin_schedule_reaches_the_algorithm(dataset_file):
    args = train_cmd.build_parser().parse_args(args_for(dataset_file, Path("unused"), params=("iql.learning_rate:lin_3e-4",)))
    run, _ = hyperparams.resolve_config(args)
    lr = run.algo.algo_kwargs()["learning_rate"]
    assert isinstance(lr, LinearSchedule) and lr(1.0) == 3e-4 and lr(0.5) == 1.5e-4
    assert run.to_dict()["iql"]["learning_rate"] == "lin_3e-4"


def _weights_hash(path: Path) -> str:
    from stable_baselines3.common.save_util import load_from_zip_file

    _, params, _ = load_from_zip_file(path)
    h = hashlib.sha256()
    for _, v in sorted(params["policy"].items()):
        h.update(v.numpy().tobytes())
    return h.hexdigest()


def test_config_yml_is_complete_and_reproduces_the_run(dataset_file, tmp_path, monkeypatch):
    monkeypatch.setenv("SB3_PREF_DATA", str(tmp_path / "data"))
    logs = tmp_path / "logs"
    assert train_cmd.main(args_for(dataset_file, logs, "--seed", "3", "--verbose", "0", params=("augmentation.z:2.5",))) == 0
    first = logs / "iql" / "point-reach_1"
    config = yaml.safe_load((first / "config.yml").read_text())
    assert config["seed"] == 3 and config["dataset"] == str(dataset_file) and config["augmentation"]["z"] == 2.5
    assert config["score"]["hidden_sizes"] == [256, 256] and "n_init" in config["augmentation"]  # defaults spelled out
    RunConfig.from_dict("iql", "point-reach", {k: v for k, v in config.items() if k not in hyperparams.RUN_KEYS}).validate()
    # Only the config file: the seed, the dataset and every hyperparameter come from it.
    again = ["--env", "point-reach", "-conf", str(first / "config.yml"), "-f", str(logs), "--verbose", "0", "--no-cache"]
    assert train_cmd.main(again) == 0
    second = logs / "iql" / "point-reach_2"
    assert (first / "feedback.csv").read_bytes() == (second / "feedback.csv").read_bytes()
    assert (first / "augmented_preferences.csv").read_bytes() == (second / "augmented_preferences.csv").read_bytes()
    assert _weights_hash(first / "point-reach.zip") == _weights_hash(second / "point-reach.zip")
    assert yaml.safe_load((second / "config.yml").read_text())["augmentation"] == config["augmentation"]


def test_lire_plus_cuda_runs_through_the_pipeline(tmp_path, monkeypatch, one_thread):
    """X+Y exists in every entry point: LiRE spends the label budget, CUDA augments LiRE's pairs."""
    from sb3_pref.envs.point import make_point_dataset
    from sb3_pref.pipeline import run_pipeline

    monkeypatch.setenv("SB3_PREF_DATA", str(tmp_path / "cache"))
    ds = make_point_dataset(30, seed=0)
    kw = {"n_feedback": 30, "segment_length": SEG, "score_kwargs": {"n_members": 2, "n_epochs": 2},
          "augment_kwargs": {"n_pairs": 40, "n_candidates": 100, "k_max": 6}, "relabel_rewards": False,
          "verbose": 0}  # fmt: skip
    result = run_pipeline("point-reach", ds, augment="lire+cuda", reward=None, seed=0, **kw)
    assert list(result.stages) == ["dataset", "labels", "ranking", "score", "augment"]
    ranked = result.stages["ranking"].output.refined
    assert result.preferences is ranked and set(ranked.source) == {"lire"}  # the ranking's pairs are the labels
    assert set(result.augmented.source) == {"aug:cuda"} and len(result.refined) == len(ranked) + len(result.augmented)
    assert result.diagnostics["ranking_cache_hit"] is False and result.diagnostics["method"] == "cuda"
    again = run_pipeline("point-reach", ds, augment="lire+cuda", reward=None, seed=0, **kw)
    assert again.cache_hits == {"ranking": True, "score": True, "augment": True}
