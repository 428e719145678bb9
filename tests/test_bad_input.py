"""Bad input, one table: each case runs a CLI, asserts exit code 2 and the exact message (no traceback), and that
no file in its folder changed or appeared (checksums before and after). The label server's cases are in
tests/test_label_server.py."""

from __future__ import annotations

import hashlib
import os
import pickle
import shutil
from pathlib import Path

import numpy as np
import pytest

from sb3_pref.commands.main import main
from sb3_pref.data.teacher import ScriptedTeacher
from sb3_pref.envs.point import make_point_dataset

SEG = 10


class Marker:
    """An ordinary class: a pickle of it needs trust."""


class _Evil:
    """A pickle that would run a command when loaded."""

    def __reduce__(self):
        return (os.system, ("touch PWNED",))


def _make_inputs(folder: Path) -> None:
    ds = make_point_dataset(20, seed=0)
    ds.save(folder / "point.npz")
    other = make_point_dataset(20, seed=1)
    ScriptedTeacher(segment_length=SEG).sample(other, 5, SEG, seed=0).save(folder / "labels_other.csv")
    with open(folder / "evil.pkl", "wb") as fh:
        pickle.dump({"observations": _Evil()}, fh)
    with open(folder / "evil_labels.pkl", "wb") as fh:
        pickle.dump({"indices_1": _Evil(), "indices_2": [0], "human_label": [1]}, fh)
    shutil.copy(folder / "evil_labels.pkl", folder / "labels.csv")  # a pickle named like a CSV
    arrays = dict(np.load(folder / "point.npz"))
    np.savez(folder / "object.npz", **{**arrays, "actions": np.array([object()] * len(arrays["actions"]), dtype=object)})
    np.savez(folder / "badmeta.npz", **{**arrays, "metadata": np.array("{not json")})
    huge = arrays["rewards"].astype(np.float64)
    huge[3] = 1e300  # finite as float64, inf as float32
    np.savez(folder / "huge.npz", **{**arrays, "rewards": huge})
    wide = {**arrays, "observations": np.pad(arrays["observations"], ((0, 0), (0, 1))),
            "next_observations": np.pad(arrays["next_observations"], ((0, 0), (0, 1)))}
    np.savez(folder / "wide.npz", **wide)  # one observation column more than point-reach has
    np.savez(folder / "complex.npz", **{**arrays, "observations": arrays["observations"] + 1j})
    as_text = arrays["next_observations"].astype("S12")  # b"0.12345": parsed as a number by a float cast
    np.savez(folder / "bytes.npz", **{**arrays, "next_observations": as_text})
    np.savez(folder / "words.npz", **{**arrays, "next_observations": np.full(as_text.shape, b"abc")})
    with open(folder / "complex.pkl", "wb") as fh:  # a LiRE buffer
        pickle.dump({"observations": arrays["observations"] + 1j, "next_observations": arrays["next_observations"],
                     "actions": arrays["actions"], "rewards": arrays["rewards"],
                     "dones": arrays["terminals"] | arrays["timeouts"]}, fh)  # fmt: skip
    (folder / "lire.txt").write_text(f"{10**30} 5 1\n")
    (folder / "ranked.txt").write_text(f"0 [3, {10**30}]\n1 [7]\n")
    (folder / "empty.hdf5").write_bytes(b"")
    (folder / "garbage.hdf5").write_bytes(b"garbage" * 10)
    (folder / "afile").write_text("x")
    (folder / "adir").mkdir()
    (folder / "dir.npz").mkdir()
    run = folder / "bench" / "runs" / "point-reach" / "gt" / "seed_0" / "iql" / "point-reach_1"
    run.mkdir(parents=True)
    (run / "summary.json").write_text('{"success_rate": 0.5, "mean_ret')  # cut by a full disk or a kill
    (folder / "dir.npz" / "keep").write_text("x")
    (folder / "latin.yml").write_bytes("default:\n  iql:\n    n_timesteps: 5  # caf\xe9\n".encode("latin-1"))
    (folder / "deep.yml").write_text("a: " + "[" * 5000 + "]" * 5000 + "\n")
    (folder / "bomb.yml").write_text("a: &a [1, 1, 1, 1, 1, 1, 1, 1, 1]\n" + "".join(
        f"{c}: &{c} [{', '.join([f'*{p}'] * 9)}]\n" for p, c in zip("abcde", "bcdef", strict=True)))
    (folder / "loop.yml").write_text("a: &a [1, *a]\n")
    (folder / "unclosed.yml").write_text("default:\n  iql: [1, 2\n")
    # 43 bytes of pickle for list(range(3 * 10**7)) (1.9 GB), 65 for bytes(1.25e9) through copyreg._reconstructor
    (folder / "range.pkl").write_bytes(b"\x80\x04cbuiltins\nlist\ncbuiltins\nrange\nJ\x80\xc3\xc9\x01\x85R\x85R.")
    (folder / "reconstructor.pkl").write_bytes(
        b"ccopyreg\n_reconstructor\n(cbuiltins\nbytes\ncbuiltins\nbytes\nJ\x80\xb2\x80\x4atR.")
    (folder / "persid.pkl").write_bytes(b"\x80\x04Pabc\n.")


TRAIN = ["train", "--env", "point-reach", "-n", "5", "--eval-freq", "-1", "--n-feedback", "10", "-f", "logs",
         "-params", f"feedback.segment_length:{SEG}"]  # fmt: skip
AUGMENT = ["augment", "--env", "point-reach", "--dataset", "point.npz", "--segment-length", str(SEG), "--out", "aug"]
PWN = "iql.policy_kwargs:dict(a=__import__('os').system('touch PWNED'))"
BOMB = "{a: &a [1, 1, 1, 1, 1, 1, 1, 1, 1], " + ", ".join(f"{c}: &{c} [{', '.join([f'*{p}'] * 9)}]"
                                                         for p, c in zip("abcde", "bcdef", strict=True)) + "}"
BUDGET = (" from a {size}-byte file, over what an untrusted pickle may allocate (16 x its size, at least 64 MiB); set "
          "SB3_PREF_PICKLE_MAX_BYTES (bytes, or 'unlimited') to raise the limit, or pass trust_pickle=True "
          "(--trust-pickle) if you trust this file")

CASES = [
    # code never runs from a config or a data file
    ([*TRAIN, "--dataset", "point.npz", "-params", PWN],
     """iql.policy_kwargs: "__import__('os').system" is not allowed in"""),
    ([*TRAIN, "--dataset", "evil.pkl"],
     "evil.pkl: the pickle holds posix.system, which an untrusted pickle may not"),
    ([*TRAIN, "--dataset", "point.npz", "--feedback-file", "evil_labels.pkl"],
     "evil_labels.pkl: the pickle holds posix.system, which an untrusted pickle may not"),
    ([*TRAIN, "--dataset", "point.npz", "--feedback-file", "labels.csv"],
     "labels.csv: is named .csv but holds a pickle; rename it to .pkl if it is a label pickle"),
    ([*AUGMENT[:4], "evil.pkl", *AUGMENT[5:]], "evil.pkl: the pickle holds posix.system"),
    (["collect", "--env", "point-reach", "--policy", "point.npz", "--out", "c.npz"],
     "point.npz: field '--policy': an SB3 model zip holds cloudpickled objects, and loading it runs code"),
    # resources: a YAML alias bomb, a pickle that asks for gigabytes
    ([*TRAIN, "--dataset", "point.npz", "-conf", "bomb.yml"],
     "bomb.yml: line 6, column 4: expands to over 200000 values once its aliases are written out"),
    ([*TRAIN, "--dataset", "point.npz", "-conf", "loop.yml"],
     "loop.yml: line 1, column 4: an alias refers to the value that holds it"),
    ([*TRAIN, "--dataset", "point.npz", "-params", f"iql.policy_kwargs:{BOMB}"],
     f"error: '{BOMB[:60]}... (195 more characters)': line 1, column 216: expands to over 200000 values once its "
     "aliases are written out"),
    ([*TRAIN, "--dataset", "point.npz", "-params", f"feedback.teacher:{BOMB}"],
     "line 1, column 216: expands to over 200000 values once its aliases are written out"),
    ([*TRAIN, "--dataset", "range.pkl"],
     "range.pkl: the pickle would build more than 67108864 bytes (builtins.list would take 1920000000 bytes)"
     + BUDGET.format(size=43)),
    ([*TRAIN, "--dataset", "reconstructor.pkl"],
     "reconstructor.pkl: the pickle would build more than 67108864 bytes (copyreg._reconstructor would take "
     "1249948288 bytes)" + BUDGET.format(size=65)),
    # one line where a traceback or a multi-line message was
    ([*TRAIN, "--dataset", "point.npz", "-conf", "adir"], "adir: is a folder, not a YAML file"),
    ([*TRAIN, "--dataset", "point.npz", "--feedback-file", "adir"], "adir: is a folder, not a feedback file"),
    ([*TRAIN, "--dataset", "point.npz", "-conf", "latin.yml"],
     "latin.yml: is not UTF-8 text (byte 0xe9 on line 3); save it as UTF-8"),
    ([*TRAIN, "--dataset", "point.npz", "-conf", "deep.yml"], "deep.yml: line 1, column 67: nested deeper than 64 levels"),
    ([*TRAIN, "--dataset", "point.npz", "-conf", "unclosed.yml"],
     "unclosed.yml: not plain YAML (while parsing a flow sequence: expected ',' or ']', but got '<stream end>' at "
     "line 3, column 1)"),
    ([*TRAIN, "--dataset", "point.npz", "--feedback-file", "persid.pkl"],
     "persid.pkl: not a readable pickle file (UnpicklingError: A load persistent id instruction was encountered, but "
     "no persistent_load function was specified.)"),
    ([*TRAIN, "--dataset", "point.npz", "-params", "feedback.teacher:" + "x" * 100_000],
     "... (99"),  # the value is cut: the line stays short (checked below)
    # broken or foreign data files
    ([*TRAIN, "--dataset", "object.npz"],
     "object.npz: field 'actions': holds a non-numeric (object) array, which needs pickle to load"),
    ([*TRAIN, "--dataset", "badmeta.npz"], "badmeta.npz: field 'metadata': is not valid JSON"),
    ([*TRAIN, "--dataset", "huge.npz"], "huge.npz: field 'rewards': contains NaN or inf (first at index (3,))"),
    ([*TRAIN, "--dataset", "complex.npz"],
     "complex.npz: field 'observations': holds complex numbers (dtype complex64); store real numbers"),
    ([*TRAIN, "--dataset", "complex.pkl"],
     "complex.pkl: field 'observations': holds complex numbers (dtype complex64); store real numbers"),
    ([*TRAIN, "--dataset", "bytes.npz"], "bytes.npz: field 'next_observations': holds text or raw bytes (dtype |S12), "
                                         "not numbers"),
    ([*TRAIN, "--dataset", "words.npz"], "words.npz: field 'next_observations': holds text or raw bytes"),
    ([*TRAIN, "--dataset", "empty.hdf5"], "empty.hdf5: not a readable HDF5 file"),
    ([*TRAIN, "--dataset", "garbage.hdf5"], "garbage.hdf5: not a readable HDF5 file"),
    ([*TRAIN, "--dataset", "point.npz", "--feedback-file", "lire.txt"],
     f"lire.txt: field 'idx1': line 1: {10**30} is out of range"),
    ([*TRAIN, "--dataset", "point.npz", "--feedback-file", "ranked.txt"],
     f"ranked.txt: field 'start': line 1: {10**30} is out of range"),
    # labels tied to their dataset
    ([*TRAIN, "--dataset", "point.npz", "--feedback-file", "labels_other.csv"],
     "labels_other.csv: field 'dataset': these labels were made on another dataset"),
    # folders
    (["train", "--env", "point-reach", "--dataset", "point.npz", "-f", "afile", "-n", "5", "--eval-freq", "-1",
      "--n-feedback", "10", "-params", f"feedback.segment_length:{SEG}"],
     "afile/iql: cannot create this folder (Not a directory)"),
    # ranges, before anything runs
    (["collect", "--env", "point-reach", "--max-episode-steps", "0", "--out", "c.npz"],
     "field '--max-episode-steps': must be a positive integer, got 0"),
    ([*AUGMENT, "--method", "confidence", "--tau", "2"], "augmentation.tau must lie in [0, 1], got 2.0"),
    ([*AUGMENT, "--n-members", "0"], "score.n_members must be a positive integer, got 0"),
    ([*AUGMENT, "--n-pairs", "-1"], "augmentation.n_pairs must be a positive integer, got -1"),
    ([*AUGMENT, "--z", "nan"], "augmentation.z must be a finite number, got nan"),
    ([*AUGMENT, "--n-feedback", "0"], "feedback.n_feedback must be a positive integer, got 0"),
    ([*AUGMENT, "--method", "cdua"], "unknown augmentation.method 'cdua' (did you mean 'cuda'?)"),
    # outputs that are in the way, found before any stage
    ([*AUGMENT[:-1], "afile"], "afile: field '--out': is a file, not a folder"),
    ([*AUGMENT[:-1], "afile/sub", "--force"], "afile/sub: field '--out': cannot become a folder: afile is a file"),
    (["collect", "--env", "point-reach", "--episodes", "2", "--out", "adir", "--force"],
     "adir: field 'out': is a folder; out names the .npz file to write (e.g. out/data.npz)"),
    (["collect", "--env", "point-reach", "--episodes", "2", "--out", "dir", "--force"],
     "dir.npz: field 'out': is a folder, not a dataset file; it is never replaced"),
    # the benchmark grid
    (["benchmark", "--envs", "../../x", "--methods", "gt", "--seeds", "0", "--out", "bench", "--aggregate-only"],
     "error: --envs '../../x' is not a task name (a run folder under --out is named after it)"),
    (["benchmark", "--envs", "point-reach", "--methods", "gt", "--seeds", "-1", "--out", "bench", "--dry-run"],
     "error: --seeds must be integers >= 0 (a grid's seeds are fixed), got -1"),
    (["benchmark", "--envs", "point-reach", "--methods", "gt", "--seeds", "0", "--out", "bench", "--aggregate-only"],
     "bench/runs/point-reach/gt/seed_0/iql/point-reach_1/summary.json: not valid JSON (Unterminated string starting "
     "at: line 1, column 23); delete the run folder to rerun it"),
    # values that would reach a stage unchecked
    ([*TRAIN, "--dataset", "wide.npz"],
     "wide.npz: field 'observations': width 5 does not match point-reach's observation space of shape (4,); the "
     "dataset was made on another env"),
    ([*AUGMENT[:4], "wide.npz", *AUGMENT[5:]], "wide.npz: field 'observations': width 5 does not match"),
    ([*TRAIN, "--dataset", "point.npz", "-params", "iql.policy_kwargs:dict(net_arch=[-1, 4])"],
     "error: iql.policy_kwargs.net_arch must hold positive integer widths of at most 65536, got -1 in [-1, 4]\n"),
    ([*TRAIN, "--dataset", "point.npz", "-params", "iql.policy_kwargs:dict(net_arch=[0])"],
     "iql.policy_kwargs.net_arch must hold positive integer widths of at most 65536, got 0 in [0]"),
    ([*TRAIN, "--dataset", "point.npz", "-params", "iql.policy_kwargs:dict(net_arch=[1000000000000])"],
     "iql.policy_kwargs.net_arch must hold positive integer widths of at most 65536, got 1000000000000"),
    ([*TRAIN, "--dataset", "point.npz", "-params", "iql.policy_kwargs:{net_arch: [.inf]}"],
     "iql.policy_kwargs.net_arch must hold positive integer widths of at most 65536, got inf in [inf]"),
    ([*TRAIN, "--dataset", "point.npz", "-params", "iql.policy_kwargs:dict(net_arch=dict(pi=[4], qf=[4]))"],
     "iql.policy_kwargs.net_arch as a dict needs the keys pi, qf and vf, got ['pi', 'qf']"),
    ([*TRAIN, "--dataset", "point.npz", "-params", "iql.policy_kwargs:dict(n_layers=3)"],
     "unknown iql.policy_kwargs key 'n_layers' (the policy takes net_arch, activation_fn, optimizer_class, "
     "optimizer_kwargs)"),
    ([*TRAIN, "--dataset", "point.npz", "-params", "iql.policy_kwargs:dict(activation_fn='relu')"],
     "iql.policy_kwargs.activation_fn must be one of nn.ReLU, nn.Tanh, nn.ELU, nn.LeakyReLU, nn.GELU, nn.SiLU, "
     "nn.Sigmoid, nn.Softplus, nn.Mish, nn.SELU, nn.Identity, got 'relu'; did you mean 'nn.ReLU'?"),
    # "key: value" inside the value: YAML reads a mapping, which is checked as the dict(...) string is
    ([*TRAIN, "--dataset", "point.npz", "-params", "iql.policy_kwargs:{net_arch: [64], activation_fn: tanh}"],
     "iql.policy_kwargs.activation_fn must be one of nn.ReLU, nn.Tanh,"),
    ([*TRAIN, "--dataset", "point.npz", "-params", "iql.policy_kwargs:{optimizer_class: torch.optim.Nadam}"],
     "iql.policy_kwargs.optimizer_class must be one of torch.optim.Adam, torch.optim.AdamW, torch.optim.SGD, "
     "torch.optim.RMSprop, got 'torch.optim.Nadam'"),
    ([*TRAIN, "--dataset", "point.npz", "-params", "score.hidden_sizes:[64, -1]"],
     "score.hidden_sizes must hold positive integer widths of at most 65536, got -1 in [64, -1]"),
    ([*TRAIN, "--dataset", "point.npz", "-params", "score.hidden_sizes:64"],
     "score.hidden_sizes must be a list of layer widths such as [256, 256], got 64"),
    ([*TRAIN, "--dataset", "point.npz", "-params", "iql.batch_size:100000000000"],
     "iql.batch_size must be at most 2**31 - 1, got 100000000000"),
    ([*TRAIN, "--dataset", "point.npz", "-params", "iql.batch_size:1000000"],
     "error: iql.batch_size 1000000 is more than the dataset's 433 transitions; use at most 433\n"),
    ([*TRAIN, "--dataset", "point.npz", "-params", f"feedback.segment_length:{2**62}"],
     f"feedback.segment_length must be at most 2**31 - 1, got {2**62}"),
    ([*TRAIN, "--dataset", "point.npz", "-params", "iql.gemm:blis"],
     "error: unknown iql.gemm 'blis' (did you mean 'openblas'?); choose one of mkl, mkl_mm, openblas, onednn, "
     "per_product, auto\n"),
    ([*TRAIN, "--dataset", "point.npz", "-params", "reward.gemm:MKL"],
     "error: unknown reward.gemm 'MKL'; choose one of mkl, mkl_mm, openblas, onednn, per_product, auto\n"),
]  # fmt: skip


def _snapshot(folder: Path) -> dict[str, str]:
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else "dir"
        for p in sorted(folder.rglob("*"))
    }


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    folder = tmp_path_factory.mktemp("bad_input_files")
    _make_inputs(folder)
    return folder


@pytest.mark.parametrize("argv, message", CASES, ids=[" ".join(c[0][:1] + c[0][-2:])[:60] for c in CASES])
def test_bad_input_fails_cleanly_and_writes_nothing(inputs, tmp_path, monkeypatch, capsys, argv, message):
    work = tmp_path / "work"
    shutil.copytree(inputs, work)
    monkeypatch.chdir(work)
    monkeypatch.setenv("SB3_PREF_DATA", str(tmp_path / "cache"))
    before = _snapshot(work)
    assert main(list(argv)) == 2
    err = capsys.readouterr().err
    assert message in err, err
    assert err.count("\n") == 1 and "Traceback" not in err and len(err) < 600  # one short line
    assert _snapshot(work) == before  # nothing written, nothing changed (and no PWNED)
    assert not (tmp_path / "cache").exists()  # no stage started


def test_cache_folder_that_is_a_file(inputs, tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("SB3_PREF_DATA", str(inputs / "afile"))
    monkeypatch.chdir(tmp_path)
    assert main(["train", "--env", "point-reach", "-n", "5", "--eval-freq", "-1"]) == 2
    captured = capsys.readouterr()
    assert "afile: field 'SB3_PREF_DATA': is not a folder" in captured.err and "[sb3-pref]" not in captured.out
    assert list(tmp_path.iterdir()) == []


def test_trust_pickle_opts_in(inputs, tmp_path):
    from sb3_pref.utils import DataError, read_pickle

    with open(tmp_path / "arrays.pkl", "wb") as fh:  # what LiRE writes: a dict of arrays loads without trust
        pickle.dump({"observations": np.zeros((2, 3), np.float32), "dones": np.array([0.0, 1.0])}, fh)
    data = read_pickle(tmp_path / "arrays.pkl")
    assert data["observations"].shape == (2, 3) and data["dones"][1] == 1.0

    with open(tmp_path / "object.pkl", "wb") as fh:  # any other class needs trust
        pickle.dump({"p": Marker()}, fh)
    with pytest.raises(DataError, match=r"the pickle holds .*Marker, which an untrusted pickle may not"):
        read_pickle(tmp_path / "object.pkl")
    assert isinstance(read_pickle(tmp_path / "object.pkl", trust=True)["p"], Marker)  # trusted: in full
    assert not Path("PWNED").exists()


def test_same_seed_same_bytes(tmp_path, monkeypatch):
    """The dataset .npz holds no timing and a saved model no temp-file name: the same seed gives the same bytes."""
    from sb3_pref import collect_dataset
    from sb3_pref.reward.ensemble import RewardEnsemble

    monkeypatch.setenv("SB3_PREF_DATA", str(tmp_path / "cache"))
    kw = {"source": "policy", "policy": "random", "n_episodes": 5, "seed": 0, "progress": False, "verbose": False}
    a = collect_dataset("point-reach", out=tmp_path / "a" / "d.npz", **kw)
    collect_dataset("point-reach", out=tmp_path / "b" / "d.npz", **kw)
    assert (tmp_path / "a" / "d.npz").read_bytes() == (tmp_path / "b" / "d.npz").read_bytes()
    assert "collect_seconds" in (tmp_path / "a" / "d.card.json").read_text()  # the time is in the card
    prefs = ScriptedTeacher(segment_length=5).sample(a, 10, 5, seed=0)
    model = RewardEnsemble(n_members=2, n_epochs=1).fit(prefs)
    model.save(tmp_path / "m1.pt")
    model.save(tmp_path / "m2.pt")
    assert (tmp_path / "m1.pt").read_bytes() == (tmp_path / "m2.pt").read_bytes()


def test_pickle_allocation_budget_and_its_opt_out(inputs, tmp_path, monkeypatch):
    """A restricted load may build 16 x the file's size (at least 64 MiB) through its allowed callables; the budget
    is lifted by SB3_PREF_PICKLE_MAX_BYTES, and ordinary pickles of arrays and containers never meet it."""
    import collections

    from sb3_pref.utils import DataError, read_pickle

    small = tmp_path / "small.pkl"  # list(range(1000)): 64 kB by the estimate
    small.write_bytes(b"\x80\x04cbuiltins\nlist\ncbuiltins\nrange\nM\xe8\x03\x85R\x85R.")
    assert read_pickle(small) == list(range(1000))
    monkeypatch.setenv("SB3_PREF_PICKLE_MAX_BYTES", "1000")
    with pytest.raises(DataError, match=r"small.pkl: the pickle would build more than 1000 bytes \(builtins.list would "
                                        r"take 64000 bytes\) from a 41-byte file, over what an "
                                        r"untrusted pickle may allocate \(as SB3_PREF_PICKLE_MAX_BYTES sets\); set"):
        read_pickle(small)
    monkeypatch.setenv("SB3_PREF_PICKLE_MAX_BYTES", "unlimited")
    assert read_pickle(small) == list(range(1000))
    monkeypatch.setenv("SB3_PREF_PICKLE_MAX_BYTES", "lots")
    with pytest.raises(DataError, match=r"field 'SB3_PREF_PICKLE_MAX_BYTES': must be a number of bytes or 'unlimited', "
                                        r"got 'lots'"):
        read_pickle(small)
    monkeypatch.delenv("SB3_PREF_PICKLE_MAX_BYTES")
    obj = {"a": np.arange(10.0), "b": [1.5, 2, "x"], "c": collections.OrderedDict(x=1), "d": {1, 2}, "e": frozenset([3]),
           "f": b"xyz", "g": np.float32(3), "h": range(5), "i": slice(1, 2), "j": complex(1, 2), "l": bytearray(b"ab"),
           "m": np.array(["a", "bc"]), "n": np.dtype("f4"), "o": np.zeros((2000, 100), np.float32)}
    for protocol in range(3, pickle.HIGHEST_PROTOCOL + 1):
        (tmp_path / "ok.pkl").write_bytes(pickle.dumps(obj, protocol=protocol))
        assert repr(read_pickle(tmp_path / "ok.pkl")) == repr(obj)
    with pytest.raises(DataError, match=r"builtins\.list would take 1920000000 bytes"):
        read_pickle(inputs / "range.pkl")


def test_format_sniff_accepts_a_character_cut_at_byte_4096(inputs, tmp_path):
    """A CSV of valid UTF-8 whose multi-byte character straddles the 4096-byte sniff window is still a CSV."""
    from sb3_pref.data import PreferenceDataset
    from sb3_pref.pipeline.stages import detect_feedback_format

    raw = (inputs / "labels_other.csv").read_bytes()
    head, last = raw.rstrip(b"\n").rsplit(b"\n", 1)
    prefix = head + b"\n" + last.rsplit(b",", 1)[0] + b","
    pad = 4095 - len(prefix)
    data = prefix + ("a" * (pad % 2) + "é" * (pad // 2 + 1)).encode() + b"\n"  # the source column of the last row
    assert data[4095:4097] == "é".encode()
    (tmp_path / "wide.csv").write_bytes(data)
    assert detect_feedback_format(tmp_path / "wide.csv") == "native"
    prefs = PreferenceDataset.load(tmp_path / "wide.csv")
    assert len(prefs) == 5 and str(prefs.source[-1]).endswith("é")


def test_safe_yaml_reads_the_packaged_files_as_safe_load_does(tmp_path):
    """Anchors and aliases within the expansion cap load as ``yaml.safe_load`` loads them (the packaged files use
    them); a tag is still refused."""
    import yaml

    from sb3_pref import safe_yaml
    from sb3_pref.utils import DataError

    hyperparams = Path(safe_yaml.__file__).parent / "hyperparams"
    files = sorted(hyperparams.glob("*.yml"))
    assert files and any("&" in f.read_text() for f in files)
    for path in files:
        assert safe_yaml.load_file(path) == yaml.safe_load(path.read_text()), path
    assert safe_yaml.loads("{a: &x [1, 2], b: *x}") == {"a": [1, 2], "b": [1, 2]}
    (tmp_path / "tag.yml").write_text("seed: !!python/object/apply:os.system ['touch PWNED']\n")
    with pytest.raises(DataError, match=r"tag.yml: not plain YAML \(could not determine a constructor for the tag "
                                        r"'tag:yaml.org,2002:python/object/apply:os.system'\)$"):
        safe_yaml.load_file(tmp_path / "tag.yml")
    assert not Path("PWNED").exists()


def test_seed_minus_one_draws_a_seed_and_records_it(inputs, tmp_path, monkeypatch, capsys):
    """rl-zoo's --seed -1: a random seed, recorded in config.yml, summary.json and command.txt; passing the recorded
    seed back gives the same weights."""
    import json
    import zipfile

    import yaml

    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("SB3_PREF_DATA", str(tmp_path / "cache"))
    shutil.copy(inputs / "point.npz", tmp_path / "point.npz")
    argv = ["train", "--env", "point-reach", "-n", "5", "--eval-freq", "-1", "--eval-episodes", "1", "--dataset",
            "point.npz", "--reward", "gt", "-f", "logs", "--verbose", "0"]  # fmt: skip
    for _ in range(2):
        assert main([*argv, "--seed", "-1"]) == 0
    seeds = []
    for k in (1, 2):
        run = tmp_path / "logs" / "iql" / f"point-reach_{k}"
        seed = yaml.safe_load((run / "config.yml").read_text())["seed"]
        assert isinstance(seed, int) and seed >= 0
        assert json.loads((run / "summary.json").read_text())["seed"] == seed
        assert f"--seed {seed}" in (run / "command.txt").read_text()
        seeds.append(seed)
    assert main([*argv, "--seed", str(seeds[0])]) == 0

    def weights(k: int) -> bytes:
        with zipfile.ZipFile(tmp_path / "logs" / "iql" / f"point-reach_{k}" / "point-reach.zip") as zf:
            return zf.read("policy.pth")

    assert weights(3) == weights(1) and weights(2) != weights(1)
    capsys.readouterr()

    monkeypatch.setattr("sys.argv", ["sb3-pref", "collect"])
    assert main(["collect", "--env", "point-reach", "--source", "policy", "--policy", "random", "--episodes", "2",
                 "--seed", "-1", "--out", "c.npz", "--no-progress"]) == 0  # fmt: skip
    from sb3_pref.data import OfflineDataset

    drawn = OfflineDataset.load(tmp_path / "c.npz").metadata["seed"]
    assert isinstance(drawn, int) and drawn >= 0 and f"--seed -1: drew seed {drawn}" in capsys.readouterr().out


def test_tensorboard_flag_without_tensorboard(inputs, tmp_path, monkeypatch, capsys):
    """-tb with tensorboard unimportable fails before the run folder, the cache or any stage."""
    import sys

    work = tmp_path / "work"
    shutil.copytree(inputs, work)
    monkeypatch.chdir(work)
    monkeypatch.setenv("SB3_PREF_DATA", str(tmp_path / "cache"))
    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", None)  # import raises ImportError
    before = _snapshot(work)
    assert main([*TRAIN, "--dataset", "point.npz", "-tb", "tb"]) == 2
    err = capsys.readouterr().err
    assert "error: -tb/--tensorboard-log needs the tensorboard package (import of torch.utils.tensorboard halted; " \
           "None in sys.modules); pip install tensorboard, or leave -tb out\n" in err, err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert _snapshot(work) == before and not (tmp_path / "cache").exists()


def test_full_disk_leaves_no_partial_file_and_says_so(inputs, tmp_path, monkeypatch, capsys):
    """ENOSPC while the model zip is written: no 0-byte or partial zip at its final path, failed.json (not
    running.json) with the message, one line on stderr, exit 2."""
    import errno
    import json

    from stable_baselines3.common import base_class

    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("SB3_PREF_DATA", str(tmp_path / "cache"))
    shutil.copy(inputs / "point.npz", tmp_path / "point.npz")

    def full_disk(save_path, *args, **kwargs):
        Path(save_path).write_bytes(b"PK\x03\x04partial")  # what a write cut short leaves
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(base_class, "save_to_zip_file", full_disk)
    argv = ["train", "--env", "point-reach", "-n", "5", "--eval-freq", "-1", "--eval-episodes", "1", "--dataset",
            "point.npz", "--reward", "gt", "-f", "logs", "--verbose", "0"]  # fmt: skip
    assert main(argv) == 2
    run = tmp_path / "logs" / "iql" / "point-reach_1"
    message = (f"{run.relative_to(tmp_path)}: no space left on device; the run stopped and no partial file was left in "
               "place (failed.json records this); free some space and start it again")  # fmt: skip
    err = capsys.readouterr().err
    assert err == f"sb3-pref train: error: {message}\n", err
    assert json.loads((run / "failed.json").read_text()) == {"error": message}
    assert sorted(p.name for p in run.iterdir()) == ["command.txt", "config.yml", "diagnostics.json", "failed.json",
                                                     "point-reach", "progress.csv"]  # fmt: skip
    assert not any(p.stat().st_size == 0 for p in run.rglob("*") if p.is_file() and p.name != "progress.csv")


def test_resolve_seed_rewrites_the_recorded_command_line(capsys):
    """--seed -1 and --seed=-1: the drawn seed replaces -1 in args.seed and in the arguments a run records; label
    and collect say so in --help."""
    import argparse

    from sb3_pref.commands.common import MAX_RANDOM_SEED, resolve_seed
    from sb3_pref.commands.main import build_parser

    for argv in (["--env", "x", "--seed", "-1"], ["--env", "x", "--seed=-1"]):
        args = argparse.Namespace(seed=-1, _argv=list(argv))
        resolve_seed(args)
        assert 0 <= args.seed < MAX_RANDOM_SEED and str(args.seed) in args._argv[-1] and "-1" not in args._argv
    kept = argparse.Namespace(seed=7, _argv=["--seed", "7"])
    resolve_seed(kept)
    assert kept.seed == 7 and kept._argv == ["--seed", "7"]
    for command in ("label", "collect", "train"):
        parser, _ = build_parser([command])
        with pytest.raises(SystemExit):
            parser.parse_args([command, "--help"])
        assert "-1: a random seed, drawn once and recorded" in " ".join(capsys.readouterr().out.split())
