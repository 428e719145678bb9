"""benchmarks/speed/harness.py: the interleaving order, the summary, the CSV's columns and round trip, the machine."""

from __future__ import annotations

import argparse
import csv
import importlib.util
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def harness():
    spec = importlib.util.spec_from_file_location("speed_harness", ROOT / "benchmarks" / "speed" / "harness.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def test_blocks_alternate_the_order_and_time_the_calls_that_return_none(harness):
    calls = []
    ticks = iter(range(100))

    def case(name, seconds):
        return lambda: calls.append(name) or seconds

    cases = {"a": case("a", None), "b": case("b", 0.5), "c": case("c", None)}
    out = harness.run_blocks(cases, blocks=3, warmup=True, clock=lambda: float(next(ticks)))
    assert calls == ["a", "b", "c", "a", "b", "c", "c", "b", "a", "a", "b", "c"]  # warm-up, then A B C, C B A, A B C
    assert [(m.case, m.block, m.position) for m in out] == [
        ("a", 0, 0), ("b", 0, 1), ("c", 0, 2), ("c", 1, 0), ("b", 1, 1), ("a", 1, 2), ("a", 2, 0), ("b", 2, 1),
        ("c", 2, 2)]  # fmt: skip
    assert {m.seconds for m in out if m.case != "b"} == {1.0} and {m.seconds for m in out if m.case == "b"} == {0.5}
    with pytest.raises(harness.HarnessError, match=r"^blocks must be at least 1, got 0$"):
        harness.run_blocks(cases, blocks=0)


def test_summary_best_median_and_the_per_block_ratio(harness):
    M = harness.Measurement
    rows = [M("old", 0, 0, 2.0, 0.1), M("new", 0, 1, 1.0, 0.1), M("new", 1, 0, 3.0, 0.1), M("old", 1, 1, 4.0, 0.1),
            M("old", 2, 0, 9.0, 0.1), M("new", 2, 1, 1.5, 0.1)]  # fmt: skip
    s = harness.summarize(rows, baseline="old")
    assert s["new"] == {"best": 1.0, "median": 1.5, "blocks": 3.0, "ratio": 2.0}  # ratios 2, 4/3, 6: median 2
    assert s["old"]["ratio"] == 1.0 and s["old"]["median"] == 4.0
    with pytest.raises(harness.HarnessError, match=r"^baseline 'ref' is not a case \(cases: old, new\)$"):
        harness.summarize(rows, baseline="ref")


def test_csv_columns_and_round_trip(harness, tmp_path):
    machine = {c: f"<{c}>" for c in harness.MACHINE_COLUMNS}
    parser = argparse.ArgumentParser()
    harness.add_arguments(parser)
    args = parser.parse_args(["--csv", str(tmp_path / "x.csv"), "--tag", "new"])
    rec = harness.Recorder("toy", params={"n": 3}, csv_path=args.csv, tag=args.tag, machine=machine)
    rec.extend([harness.Measurement("a", 0, 0, 0.125, 0.5), harness.Measurement("b", 0, 1, 1 / 3, 0.5)])
    rec.write()
    rec.write()  # appended, the header once
    with (tmp_path / "x.csv").open() as f:
        assert tuple(next(csv.reader(f))) == harness.COLUMNS
    rows = harness.read_csv(tmp_path / "x.csv")
    assert len(rows) == 4 and [r["case"] for r in rows] == ["a", "b", "a", "b"]
    assert float(rows[1]["seconds"]) == 1 / 3  # repr: the float comes back exactly
    assert rows[0]["params"] == '{"n": 3}' and rows[0]["tag"] == "new" and rows[0]["cpu_flags"] == "<cpu_flags>"
    assert "| a | 0.125 | 0.125 | 1 | 1.00x |" in rec.table(baseline="a")
    (tmp_path / "bad.csv").write_text("case,seconds\na,1\n")
    with pytest.raises(harness.HarnessError, match=r"bad.csv: not a speed-harness CSV \(columns missing: benchmark,"):
        harness.write_csv(tmp_path / "bad.csv", rec.rows())
    assert (tmp_path / "bad.csv").read_text() == "case,seconds\na,1\n"  # left as it was
    with pytest.raises(harness.HarnessError, match=r"new.csv: a row lacks the columns cpu_model"):
        harness.write_csv(tmp_path / "new.csv", [{c: 1 for c in harness.COLUMNS if c != "cpu_model"}])
    assert not (tmp_path / "new.csv").exists()


def test_machine_info_fields(harness):
    import torch

    info = harness.machine_info()
    assert tuple(info) == harness.MACHINE_COLUMNS and all(isinstance(v, str) and v for v in info.values())
    assert info["torch_version"] == torch.__version__ and info["cpu_count"].isdigit()
    assert set(info["cpu_flags"].split()) <= set(harness.FLAGS) | {"none"}
    text = "processor\t: 0\nmodel name\t: AMD EPYC 7B13\nflags\t\t: fpu sse2 avx2 fma avx512f avx512_bf16\n"
    assert harness._cpuinfo(text) == ("AMD EPYC 7B13", {"fpu", "sse2", "avx2", "fma", "avx512f", "avx512_bf16"})
    config = "  - CPU capability usage: AVX512\n  - Build settings: BLAS_INFO=mkl, BUILD_TYPE=Release, LAPACK_INFO=mkl"
    assert harness.torch_build(config) == ("mkl", "AVX512") and harness.torch_build("") == ("unknown", "unknown")


def test_ensemble_speed_writes_one_row_per_block_and_case_and_matches_the_loop(harness, tmp_path, capsys, one_thread):
    """A speed script on the harness end to end (tiny sizes): its rows, and the looped baseline is the same training."""
    spec = importlib.util.spec_from_file_location("ensemble_speed", ROOT / "benchmarks" / "speed" / "ensemble_speed.py")
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    out = tmp_path / "speed.csv"
    argv = ["--members", "2", "--pairs", "16", "--length", "5", "--hidden", "8", "--epochs", "2", "--repeats", "2",
            "--csv", str(out), "--tag", "t"]  # fmt: skip
    assert script.main(argv) == 0
    printed = capsys.readouterr().out
    diff = float(printed.split("max |prediction difference| after training: ")[1].split()[0])
    assert diff < 1e-5
    rows = sys.modules["harness"].read_csv(out)
    assert [(r["case"], r["block"], r["position"]) for r in rows] == [
        ("looped", "0", "0"), ("vectorized", "0", "1"), ("vectorized", "1", "0"), ("looped", "1", "1")]  # fmt: skip
    assert {r["benchmark"] for r in rows} == {"ensemble_speed"} and {r["tag"] for r in rows} == {"t"}
    assert '"members": 2' in rows[0]["params"] and float(rows[0]["seconds"]) > 0


def test_record_appends_one_row_and_rejects_bad_input(harness, tmp_path, capsys):
    """``harness.py record``: the shell benchmarks' way into the CSVs."""
    out = tmp_path / "main.csv"
    argv = ["record", "time_main_command", "main command: iql", "12.5", "--params", '{"ref": "abc"}', "--csv", str(out)]
    assert harness.main(argv) == 0
    (row,) = harness.read_csv(out)
    assert (row["benchmark"], row["case"], float(row["seconds"]), row["params"]) == (
        "time_main_command", "main command: iql", 12.5, '{"ref": "abc"}')  # fmt: skip
    capsys.readouterr()
    assert harness.main(["record", "b", "c", "nan", "--csv", str(out)]) == 2
    assert capsys.readouterr().err == "harness.py: error: seconds must be a finite number >= 0, got nan\n"
    assert harness.main(["record", "b", "c", "1", "--params", "[1]", "--csv", str(out)]) == 2
    assert capsys.readouterr().err == "harness.py: error: --params: not a JSON object (not an object): '[1]'\n"
    assert len(harness.read_csv(out)) == 1  # nothing appended by the refused calls
    assert harness.main(["record", "b", "c", "1", "d", "--csv", str(out)]) == 2
    assert capsys.readouterr().err == "harness.py: error: record takes CASE SECONDS pairs, got 3 values\n"
    assert harness.main(["record", "t", "total", "3.5", "stage", "1.25", "--csv", str(out)]) == 0  # one run, one stamp
    total, stage = harness.read_csv(out)[1:]
    assert (total["case"], stage["case"], float(stage["seconds"])) == ("total", "stage", 1.25)
    assert total["utc"] == stage["utc"]


def test_sac_update_breakdown_accounts_for_every_matmul_of_the_fused_update(one_thread):
    """``sac_update.py --breakdown``: the products it lists are the fused update's whole matmul work, the actor loss's
    backward (rows per critic varying from update to update) summed into one row per shape pattern."""
    sys.path.insert(0, str(ROOT / "benchmarks" / "speed"))
    try:
        spec = importlib.util.spec_from_file_location("sac_update_script", ROOT / "benchmarks" / "speed" / "sac_update.py")
        script = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(script)
        from sb3_pref.algos.sac import SAC

        model = script.make_model(SAC, n=500)
        rows, ms = script.product_breakdown(model, updates=4, batch_size=32)
        least = script.sac_step_flops(32, 39, 4)  # without the bias rows that the fused layout folds into products
    finally:
        sys.path.remove(str(ROOT / "benchmarks" / "speed"))
    flop = sum(r["flop"] for r in rows)
    assert least < flop < 1.02 * least and ms > 0
    shapes = {r["shape"] for r in rows}
    # the actor's backward through each sample's minimum critic (k rows), the critics' first layer, the actor on
    # [obs; next_obs] (2 B rows) and its heads
    assert {"k x 256 x 256", "k x 256 x 4", "2 x 32 x 44 x 256", "64 x 257 x 256", "8 x 257 x 64"} <= shapes


def test_sac_update_times_each_gemm_route_against_the_same_sb3_rounds(tmp_path, capsys, monkeypatch, one_thread):
    """``sac_update.py --gemm mkl mkl_mm``: a CSV row per round and route, both routes timed against the same SB3
    rounds; an unknown route is refused before anything is timed."""
    monkeypatch.setenv("SB3_PREF_GEMM_CACHE", str(tmp_path / "gemm.json"))
    sys.path.insert(0, str(ROOT / "benchmarks" / "speed"))
    try:
        spec = importlib.util.spec_from_file_location("sac_update_routes", ROOT / "benchmarks" / "speed" / "sac_update.py")
        script = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(script)
        out = tmp_path / "sac.csv"
        argv = ["sac_update.py", "--rounds", "2", "--steps", "1", "--batch-size", "32", "--csv", str(out)]
        monkeypatch.setattr(sys, "argv", [*argv, "--gemm", "blis"])
        with pytest.raises(SystemExit) as exc:
            script.main()
        assert exc.value.code == 2 and "--gemm: unknown route 'blis'" in capsys.readouterr().err
        assert not out.exists()
        monkeypatch.setattr(sys, "argv", [*argv, "--gemm", "mkl", "mkl_mm"])
        script.main()
    finally:
        sys.path.remove(str(ROOT / "benchmarks" / "speed"))
    rows = list(csv.DictReader(out.open()))
    assert [(r["round"], r["gemm"]) for r in rows] == [("0", "mkl"), ("0", "mkl_mm"), ("1", "mkl"), ("1", "mkl_mm")]
    assert rows[0]["sb3_ms"] == rows[1]["sb3_ms"] and float(rows[1]["fused_ms"]) > 0
    printed = capsys.readouterr().out
    assert "fused SAC.train, gemm mkl:" in printed and "fused SAC.train, gemm mkl_mm:" in printed
