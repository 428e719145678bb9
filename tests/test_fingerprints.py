"""Regression: what a seed produces end to end (labels, augmented pairs, reward-model and IQL weights) hashes to the
golden values of tests/data/refactor_fingerprints.json. The point-reach cases (the API pipeline and the zoo CLI) run
here on tests/data/fingerprint_point_reach.npz, the dataset the script's SAC collection writes (its hash is checked
too); benchmarks/checks/refactor_fingerprints.py --check collects it anew and adds the box-close case (minutes).
fp32 bytes depend on the CPU kind (MKL's code paths), so the file keeps a set per kind and the test checks this
machine's."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
GOLDEN = Path(__file__).resolve().parent / "data" / "refactor_fingerprints.json"


@pytest.fixture(scope="module")
def script():
    path = ROOT / "benchmarks" / "checks" / "refactor_fingerprints.py"
    spec = importlib.util.spec_from_file_location("refactor_fingerprints", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def test_point_reach_hashes_match_the_golden_file(script, tmp_path, monkeypatch, one_thread):
    monkeypatch.setenv("SB3_PREF_DATA", str(tmp_path / "cache"))  # no shared cache: every stage runs
    kind = script.cpu_kind()
    recorded = json.loads(GOLDEN.read_text())
    if kind not in recorded:
        pytest.skip(f"no golden hashes for this CPU kind ({kind}): record them at a trusted commit with "
                    "python benchmarks/checks/refactor_fingerprints.py --out tests/data/refactor_fingerprints.json")
    want = recorded[kind]
    got = script.point_reach(tmp_path, dataset=GOLDEN.parent / "fingerprint_point_reach.npz")
    assert set(got) == {"dataset_point_reach", "api_point_reach", "cli_point_reach"}
    assert script.differences(got, want) == []
    assert set(want) == {*got, "dataset_box_close", "api_box_close"}  # the script's box-close case is recorded too


def test_differences_names_each_changed_or_new_hash(script):
    want = {"a": {"x": "1", "y": "2"}}
    assert script.differences({"a": {"x": "1", "y": "3"}, "b": {"z": "4"}}, want) == ["a.y: 2 -> 3", "b.z: None -> 4"]


def test_check_needs_hashes_of_this_cpu_kind_before_it_runs_anything(script, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(script, "fingerprints", lambda *a, **k: pytest.fail("ran the cases"))
    golden = tmp_path / "golden.json"
    golden.write_text(json.dumps({"SomeVendor AVX9": {}}))
    assert script.main(["--check", str(golden)]) == 2
    assert capsys.readouterr().err == (
        f"refactor_fingerprints.py: error: --check {golden} holds no hashes for this CPU kind ({script.cpu_kind()}; "
        "it has SomeVendor AVX9): record them with --out at a trusted commit first\n")


def test_cpu_kind_names_the_vendor_the_kernels_and_mkls_branch(script, monkeypatch):
    import torch

    monkeypatch.delenv("MKL_CBWR", raising=False)
    kind = script.cpu_kind()
    assert kind.split()[-1] == torch.backends.cpu.get_cpu_capability() and len(kind.split()) == 2
    monkeypatch.setenv("MKL_CBWR", "AVX2")
    assert script.cpu_kind() == f"{kind} MKL_CBWR=AVX2"
