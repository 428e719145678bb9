"""A user's own augmenter, in the user's own module, through every entry point: make_pref_env, sb3-pref train,
sb3-pref augment and the benchmark (docs/adding-an-augmenter.md shows this module)."""

from __future__ import annotations

import json
import sys
import textwrap

import numpy as np
import pytest
import yaml

from sb3_pref import make_pref_env
from sb3_pref import registry
from sb3_pref.augment import AUGMENTERS, augment_methods
from sb3_pref.commands import train as train_cmd
from sb3_pref.envs.point import make_point_dataset
from sb3_pref.registry import Registry, UnknownNameError, load_plugins
from sb3_pref.utils import DataError

# The example of docs/adding-an-augmenter.md, word for word.
MODULE = textwrap.dedent(
    '''
    import numpy as np

    from sb3_pref.augment import BaseAugmenter, register_augmenter


    @register_augmenter("extremes")
    class ExtremesAugmenter(BaseAugmenter):
        """Pairs the candidates the score ensemble ranks lowest with those it ranks highest."""

        name = "extremes"

        def __init__(self, n_pairs=1000, n_candidates=2000, segment_length=25, random_state=0):
            self.n_pairs = n_pairs
            self.n_candidates = n_candidates
            self.segment_length = segment_length
            self.random_state = random_state

        def _augment(self, n, R, u, rng):
            order = np.argsort(R)
            k = min(self.n_pairs, n // 2)
            return order[:k], order[n - k:]  # (lower, higher): the higher side is labeled preferred
    '''
)
SEG = 10


@pytest.fixture
def plugin(tmp_path, monkeypatch):
    folder = tmp_path / "plugin"
    folder.mkdir()
    (folder / "my_augmenters.py").write_text(MODULE)
    monkeypatch.syspath_prepend(str(folder))
    monkeypatch.setenv("PYTHONPATH", str(folder))  # for the benchmark's train.py processes
    monkeypatch.setenv("SB3_PREF_DATA", str(tmp_path / "data"))
    yield "my_augmenters"
    AUGMENTERS.unregister("extremes")
    sys.modules.pop("my_augmenters", None)


@pytest.fixture(scope="module")
def dataset_file(tmp_path_factory):
    return make_point_dataset(40, seed=0).save(tmp_path_factory.mktemp("plugin_data") / "point.npz")


def _tiny_train(dataset_file, logs):
    """A `sb3-pref train --augment extremes` of a few seconds on the point dataset."""
    return ["--env", "point-reach", "--dataset", str(dataset_file), "-n", "20", "--eval-freq", "-1",
            "--n-feedback", "30", "-f", str(logs), "--verbose", "0", "--augment", "extremes",
            "-params", f"feedback.segment_length:{SEG}", "score.n_epochs:1", "score.n_members:2", "reward.n_epochs:1",
            "augmentation.n_pairs:40", "augmentation.n_candidates:100", "final_eval_episodes:1"]  # fmt: skip


def test_registry_names_and_errors():
    reg: Registry[type] = Registry("widget")
    reg.register("a", int)
    reg.register("lazy", "collections:OrderedDict")
    assert list(reg) == ["a", "lazy"] and reg["lazy"].__name__ == "OrderedDict"
    with pytest.raises(UnknownNameError, match=r"unknown widget 'lazzy' \(did you mean 'lazy'\?\); choose one of a, lazy"):
        reg["lazzy"]
    with pytest.raises(ValueError, match=r"widget 'a' is already registered; pass replace=True"):
        reg.register("a", float)
    with pytest.raises(ValueError, match=r"without '\+'"):
        reg.register("x+y", float)
    with pytest.raises(DataError, match=r"field '--import': cannot import plugin module 'no_such_module_xyz'"):
        load_plugins(["no_such_module_xyz"])


def test_user_augmenter_runs_through_make_pref_env(plugin, dataset_file):
    assert "extremes" not in augment_methods()
    load_plugins([plugin])
    assert "extremes" in AUGMENTERS and "lire+extremes" in augment_methods()
    from sb3_pref import OfflineDataset

    ds = OfflineDataset.load(dataset_file)
    env = make_pref_env(
        "point-reach", dataset=ds, augment="extremes", seed=0, n_feedback=30, segment_length=SEG,
        score_kwargs={"n_members": 2, "n_epochs": 2}, reward_kwargs={"n_epochs": 1},
        augment_kwargs={"n_pairs": 40, "n_candidates": 100}, verbose=0,
    )  # fmt: skip
    result = env.get_wrapper_attr("pipeline")
    pairs = result.augmented
    assert len(pairs) == 40 and set(pairs.source) == {"aug:extremes"} and len(result.refined) == 70
    # Every augmented pair prefers the side the score ensemble ranks higher.
    step = result.score_model.predict(ds.observations, ds.actions)
    r1 = step[ds.segment_indices(pairs.episode_1, pairs.start_1, SEG)].sum(-1)
    r2 = step[ds.segment_indices(pairs.episode_2, pairs.start_2, SEG)].sum(-1)
    assert np.all((pairs.mu == 1.0) == (r2 > r1))
    assert result.diagnostics["method"] == "extremes" and result.cache_hits["score"] is False


def test_user_augmenter_runs_through_train_augment_and_benchmark(plugin, dataset_file, tmp_path, capsys):
    from sb3_pref.commands.main import main as cli_main

    tiny = _tiny_train(dataset_file, tmp_path / "logs")
    # Without --import the name is unknown, and nothing is written.
    assert train_cmd.main(tiny) == 2
    assert "unknown augmentation.method 'extremes'" in capsys.readouterr().err and not (tmp_path / "logs").exists()
    assert train_cmd.main(["--import", plugin, *tiny]) == 0
    run = tmp_path / "logs" / "iql" / "point-reach_1"
    assert json.loads((run / "diagnostics.json").read_text())["augment"] == "extremes"
    config = yaml.safe_load((run / "config.yml").read_text())
    assert config["augmentation"] == {"method": "extremes", "n_pairs": 40, "n_candidates": 100, "z": 3.1, "k_max": 10}  # iql.yml's point-reach entry
    why = "not an argument of extremes"
    assert config["ignored"] == {"augmentation.z": why, "augmentation.k_max": why}
    lines = (run / "augmented_preferences.csv").read_text().splitlines()
    assert lines[0].startswith("# sb3-pref dataset=") and len(lines) == 2 + 40  # the dataset line, the header, 40 pairs

    out = tmp_path / "aug"
    argv = ["augment", "--import", plugin, "--env", "point-reach", "--dataset", str(dataset_file), "--method", "extremes",
            "--n-feedback", "30", "--segment-length", str(SEG), "--n-pairs", "25", "--n-candidates", "100",
            "--n-members", "2", "--epochs", "1", "--out", str(out)]  # fmt: skip
    assert cli_main(argv) == 0
    stats = json.loads((out / "diagnostics.json").read_text())
    assert stats["method"] == "extremes" and stats["n_pairs"] == 25 and stats["score_cache_hit"] is True  # train's fit

    from sb3_pref.commands.benchmark import main as bench_main

    capsys.readouterr()
    argv = ["--envs", "point-reach", "--methods", "extremes", "mr-exp+extremes", "--seeds", "0", "--out",
            str(tmp_path / "bench"), "--import", plugin, "--dry-run", "--no-prepare"]  # fmt: skip
    assert bench_main(argv) == 0
    *lines, estimate = capsys.readouterr().out.splitlines()
    assert len(lines) == 2 and all("--import my_augmenters" in line for line in lines)
    assert estimate == "[benchmark] no time estimate yet: extremes, mr-exp+extremes have no finished run here to time"
    assert "--augment extremes --reward mr-linear" in lines[0] and "--augment extremes --reward mr-exp" in lines[1]


def _install_entry_point(site, package: str, value: str) -> None:
    """What pip leaves in site-packages for a package declaring ``[project.entry-points."sb3_pref.plugins"]``."""
    info = site / f"{package}-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {package}\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(f"[sb3_pref.plugins]\nextremes = {value}\n")


def test_an_installed_package_registers_its_augmenter_through_its_entry_point(plugin, dataset_file, tmp_path,
                                                                               monkeypatch, capsys):  # fmt: skip
    """No --import: the entry point of an installed package loads the module (as every CLI does at start), and
    `sb3-pref train --augment extremes` runs it."""
    site = tmp_path / "site"
    site.mkdir()
    _install_entry_point(site, "my-augmenters", plugin)
    monkeypatch.syspath_prepend(str(site))
    monkeypatch.setattr(registry, "_ENTRY_POINTS_LOADED", False)
    assert "extremes" not in AUGMENTERS
    tiny = _tiny_train(dataset_file, tmp_path / "logs")
    assert train_cmd.main(tiny) == 0
    assert "extremes" in AUGMENTERS and registry.load_entry_points() == []  # loaded once per process
    run = tmp_path / "logs" / "iql" / "point-reach_1"
    assert json.loads((run / "diagnostics.json").read_text())["augment"] == "extremes"


def test_a_broken_entry_point_fails_cleanly(tmp_path, monkeypatch, capsys):
    site = tmp_path / "site"
    site.mkdir()
    _install_entry_point(site, "broken-plugin", "no_such_plugin_module")
    monkeypatch.syspath_prepend(str(site))
    monkeypatch.setattr(registry, "_ENTRY_POINTS_LOADED", False)
    message = ("cannot load the sb3_pref.plugins entry point 'extremes' = 'no_such_plugin_module' of package "
               "'broken-plugin' (No module named 'no_such_plugin_module'); reinstall or uninstall that package")  # fmt: skip
    with pytest.raises(DataError) as err:
        registry.load_entry_points()
    assert str(err.value) == message
    monkeypatch.setattr(registry, "_ENTRY_POINTS_LOADED", False)
    assert train_cmd.main(["--env", "point-reach", "-f", str(tmp_path / "logs")]) == 2
    assert capsys.readouterr().err.strip().endswith(message) and not (tmp_path / "logs").exists()
