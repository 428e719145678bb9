"""A resumable SAC collection (source sac, checkpoint_every): killed with SIGKILL after a checkpoint and resumed,
it gives the bytes of an uninterrupted collection, which are those of the plain one (no checkpoints)."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from sb3_pref.data import OfflineDataset
from sb3_pref.data.collect import checkpoint, collect_dataset
from sb3_pref.utils import DataError, file_sha256

ROOT = Path(__file__).resolve().parent.parent
# tiny: Pendulum's 200-step episodes, a small SAC; a checkpoint at steps 200 and 400 of 600
SAC = {"policy_kwargs": {"net_arch": [32, 32]}, "batch_size": 32, "learning_starts": 50}
N, EVERY = 600, 200
SCRIPT = """
import sys
from sb3_pref.data.collect import collect_dataset
collect_dataset("Pendulum-v1", "sac", n_steps={n}, seed=3, out=sys.argv[1], progress=False, verbose=False,
                checkpoint_every={every}, checkpoint_dir=sys.argv[2], sac_kwargs={sac!r})
"""


def _collect(out: Path, **kw):
    return collect_dataset("Pendulum-v1", "sac", n_steps=N, seed=3, out=out, progress=False, verbose=False,
                           sac_kwargs=dict(SAC), **kw)  # fmt: skip


def test_killed_collection_resumes_bit_identically(tmp_path, monkeypatch):
    ckpt_root = tmp_path / "ckpt"
    folder = ckpt_root / "seed_3"
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    proc = subprocess.Popen([sys.executable, "-c", SCRIPT.format(n=N, every=EVERY, sac=SAC), str(tmp_path / "k.npz"),
                             str(ckpt_root)], env=env)  # fmt: skip
    deadline = time.time() + 240
    try:
        while not (folder / checkpoint.LATEST).is_file():
            assert proc.poll() is None and time.time() < deadline, "no checkpoint before the collection ended"
            time.sleep(0.05)
        proc.send_signal(signal.SIGKILL)  # mid-run: after the step-200 checkpoint, before the end
    finally:
        proc.wait()
    assert not (tmp_path / "k.npz").exists()
    killed_at = json.loads((folder / checkpoint.LATEST).read_text())["step"]
    assert killed_at in (200, 400)

    restored = []
    real_restore = checkpoint.restore
    monkeypatch.setattr(checkpoint, "restore", lambda ckpt, *a: restored.append(ckpt.name) or real_restore(ckpt, *a))
    resumed = _collect(tmp_path / "k.npz", checkpoint_every=EVERY, checkpoint_dir=ckpt_root)
    assert restored == [f"ckpt_{killed_at}"]  # it continued, it did not start again
    assert not folder.exists()  # the spent checkpoints are removed
    plain = _collect(tmp_path / "plain.npz")
    assert resumed.fingerprint() == plain.fingerprint() and len(resumed) == N
    assert resumed.metadata["params"] == plain.metadata["params"]


def _set_recorded_seconds(folder: Path, seconds: float | None) -> None:
    """Rewrite the latest checkpoint's recorded wall time (None: drop it, as a checkpoint of before it was kept)."""
    pointer = json.loads((folder / checkpoint.LATEST).read_text())
    state_file = folder / pointer["checkpoint"] / "state.json"
    state = json.loads(state_file.read_text())
    if seconds is None:
        del state["seconds"]
    else:
        state["seconds"] = seconds
    state_file.write_text(json.dumps(state) + "\n")
    pointer["files"]["state.json"] = file_sha256(state_file)
    (folder / checkpoint.LATEST).write_text(json.dumps(pointer))


@pytest.mark.parametrize("recorded", [1000.0, None])
def test_a_resumed_collections_card_counts_the_time_before_its_checkpoint(tmp_path, monkeypatch, recorded):
    """collect_seconds of a resumed collection is its whole wall time: the time the checkpoint recorded plus the
    resumed process's; unknown (None) after a checkpoint that did not record it."""
    from sb3_pref.data.collect import card_path

    real_save = _die_after_save(monkeypatch)
    with pytest.raises(_Killed):
        _collect(tmp_path / "a.npz", checkpoint_every=EVERY, checkpoint_dir=tmp_path / "ck")
    folder = tmp_path / "ck" / "seed_3"
    first = checkpoint.seconds_before(folder)
    assert first is not None and first > 0.0
    _set_recorded_seconds(folder, recorded)
    assert checkpoint.seconds_before(folder) == recorded
    seen = []
    monkeypatch.setattr(checkpoint, "save", lambda *a: seen.append(a[-1]) or real_save(*a))
    t0 = time.perf_counter()
    _collect(tmp_path / "a.npz", checkpoint_every=EVERY, checkpoint_dir=tmp_path / "ck")
    elapsed = time.perf_counter() - t0
    card = json.loads(card_path(tmp_path / "a.npz").read_text())
    if recorded is None:
        assert card["collect_seconds"] is None and seen == [None]  # the step-400 checkpoint: still unknown
    else:
        assert recorded < card["collect_seconds"] <= recorded + elapsed + 0.1
        assert len(seen) == 1 and recorded < seen[0] < card["collect_seconds"]
    assert checkpoint.seconds_before(tmp_path / "none") == 0.0


def test_a_checkpoint_of_another_collection_or_changed_files_is_refused(tmp_path):
    folder = tmp_path / "ck"
    folder.mkdir()
    settings = {"env": "Pendulum-v1", "seed": 0}
    (folder / "ckpt_200").mkdir()
    (folder / "ckpt_200" / "state.json").write_text("{}")
    digest = file_sha256(folder / "ckpt_200" / "state.json")
    (folder / checkpoint.LATEST).write_text(json.dumps({"checkpoint": "ckpt_200", "step": 200, "settings": settings,
                                                        "files": {"state.json": digest}}))  # fmt: skip
    assert checkpoint.latest(folder, settings) == folder / "ckpt_200"
    assert checkpoint.latest(folder, {**settings, "success_window": 50, "until_success": 0.5}) == folder / "ckpt_200"
    with pytest.raises(DataError, match=r"the checkpoint is of another collection \(differs in seed\)"):
        checkpoint.latest(folder, {**settings, "seed": 1})
    (folder / "ckpt_200" / "state.json").write_text("{} ")
    with pytest.raises(DataError, match=r"checkpoint file state.json is missing or changed \(SHA-256 mismatch\)"):
        checkpoint.latest(folder, settings)
    assert checkpoint.latest(tmp_path / "none", settings) is None


def test_checkpoints_need_both_settings_and_source_sac(tmp_path):
    with pytest.raises(DataError, match="only applies to source 'sac', not 'policy'"):
        collect_dataset("Pendulum-v1", "policy", n_episodes=1, out=tmp_path / "p.npz", checkpoint_every=10,
                        progress=False, verbose=False)  # fmt: skip
    with pytest.raises(DataError, match="must be a positive integer, got 0"):
        collect_dataset("Pendulum-v1", "sac", n_steps=10, out=tmp_path / "s.npz", checkpoint_every=0,
                        progress=False, verbose=False)  # fmt: skip
    assert not (tmp_path / "p.npz").exists() and not (tmp_path / "s.npz").exists()


class _Killed(Exception):
    pass


def _die_after_save(monkeypatch, past: int = -1):
    """Patch checkpoint.save to write its checkpoint and then raise _Killed, as a kill right after it would (at the
    first checkpoint past step ``past``); returns the real checkpoint.save."""
    real_save = checkpoint.save

    def save_then_die(folder, settings, model, *a, **k):
        real_save(folder, settings, model, *a, **k)
        if model.num_timesteps > past:
            raise _Killed

    monkeypatch.setattr(checkpoint, "save", save_then_die)
    return real_save


def _collect_until_first_checkpoint(monkeypatch, tmp_path: Path, kw: dict):
    """button-press-topdown's SAC collection into tmp_path/m.npz, checkpointing every 100 steps into tmp_path/ck,
    stopped right after its first checkpoint as a kill there would; returns checkpoint.save (patched out)."""
    real_save = _die_after_save(monkeypatch)
    with pytest.raises(_Killed):
        collect_dataset("button-press-topdown", "sac", out=tmp_path / "m.npz", checkpoint_every=100,
                        checkpoint_dir=tmp_path / "ck", **kw)  # fmt: skip
    return real_save


def test_metaworld_collection_interrupted_after_a_checkpoint_resumes_bit_identically(tmp_path, monkeypatch):
    """The MetaWorld case (a goal drawn from the env's RNG at every reset; make_env's seed applied at the first
    reset): stopped right after its first checkpoint, as a kill there would, and resumed."""
    kw = {"n_steps": 200, "seed": 1, "progress": False, "verbose": False, "env_kwargs": {"max_episode_steps": 50},
          "sac_kwargs": dict(SAC, learning_starts=20)}  # fmt: skip
    real_save = _collect_until_first_checkpoint(monkeypatch, tmp_path, kw)
    assert json.loads((tmp_path / "ck" / "seed_1" / checkpoint.LATEST).read_text())["step"] == 100
    monkeypatch.setattr(checkpoint, "save", real_save)
    restored = []
    real_restore = checkpoint.restore
    monkeypatch.setattr(checkpoint, "restore", lambda ckpt, *a: restored.append(ckpt.name) or real_restore(ckpt, *a))
    resumed = collect_dataset("button-press-topdown", "sac", out=tmp_path / "m.npz", checkpoint_every=100,
                              checkpoint_dir=tmp_path / "ck", **kw)  # fmt: skip
    plain = collect_dataset("button-press-topdown", "sac", out=tmp_path / "p.npz", **kw)
    assert restored == ["ckpt_100"] and resumed.fingerprint() == plain.fingerprint() and len(resumed) == 200


def test_a_fused_collection_resumed_past_its_first_updates_acts_as_the_uninterrupted_one(tmp_path, monkeypatch):
    """Stopped after its step-200 checkpoint (of 300; updates from step 20 on) and resumed: the fused update's
    layout is bound before the resumed run acts, as it was in the uninterrupted run (else the first action after
    the resume differs in the last bit: 1 of its 4 numbers by 6e-8 here)."""
    kw = {"n_steps": 300, "seed": 1, "progress": False, "verbose": False, "env_kwargs": {"max_episode_steps": 50},
          "sac_kwargs": dict(SAC, learning_starts=20)}  # fmt: skip
    real_save = _die_after_save(monkeypatch, past=100)
    with pytest.raises(_Killed):
        collect_dataset("button-press-topdown", "sac", out=tmp_path / "m.npz", checkpoint_every=100,
                        checkpoint_dir=tmp_path / "ck", **kw)  # fmt: skip
    monkeypatch.setattr(checkpoint, "save", real_save)
    assert json.loads((tmp_path / "ck" / "seed_1" / checkpoint.LATEST).read_text())["step"] == 200
    resumed = collect_dataset("button-press-topdown", "sac", out=tmp_path / "m.npz", checkpoint_every=100,
                              checkpoint_dir=tmp_path / "ck", **kw)  # fmt: skip
    plain = collect_dataset("button-press-topdown", "sac", out=tmp_path / "p.npz", **kw)
    np.testing.assert_array_equal(resumed.actions, plain.actions)
    assert resumed.fingerprint() == plain.fingerprint()


def test_lire_protocol_steps_card_and_bad_flags(tmp_path, capsys):
    from sb3_pref.commands.main import main
    from sb3_pref.data.collect.lire import LIRE_Q, lire_card, lire_steps
    from sb3_pref.envs.point import make_point_dataset

    assert {t: lire_steps(t) for t in LIRE_Q} == {
        "box-close": 800_000, "button-press-topdown": 100_000, "button-press-topdown-wall": 150_000,
        "dial-turn": 300_000, "drawer-open": 100_000, "lever-pull": 300_000, "sweep-into": 100_000, "sweep": 700_000,
    }  # fmt: skip
    data = make_point_dataset(20, seed=0)
    card = lire_card(data, "box-close", runs=1)
    assert card["steps_per_run"] == 800_000 and card["cut"] == "1 SAC run(s) instead of LiRE's 3"
    assert sum(card["return_histogram"]["counts"]) == data.n_episodes == card["episodes"]
    assert card["return_histogram"]["edges"][0] == data.episode_returns.min() and card["fingerprint"] == data.fingerprint()
    assert card["success_fraction"] == pytest.approx(data.episode_successes.mean())
    three = lire_card(data, "box-close", runs=3)
    assert three["cut"] is None and three["success_50_step"] is None
    from sb3_pref.data.collect.lire import SUCCESS_WINDOW, success_step

    ends = np.cumsum(data.episode_lengths)
    rate = np.array([data.episode_successes[max(0, i - 9): i + 1].mean() if i >= 9 else 0 for i in range(data.n_episodes)])
    want = int(ends[np.flatnonzero(rate >= 0.5)[0]]) if (rate >= 0.5).any() else None
    assert want is not None and success_step(data, window=10) == want
    assert SUCCESS_WINDOW == card["success_window"] == 50 and card["success_50_step"] == success_step(data) is None
    assert success_step(data, target=1.01) is None
    for argv, message in (
        (["--env", "walker-walk", "--lire"], "field 'env': LiRE's protocol has no q for 'walker-walk'"),
        (["--env", "box-close", "--lire", "--steps", "5", "--keep-last", "9"],
         "--lire fixes the data (--steps, --keep-last cannot be given with it)"),
        (["--env", "box-close", "--lire", "--source", "scripted"], "--lire fixes the data (--source scripted cannot"),
        (["--env", "box-close", "--cut", "success50"], "field 'lire': --cut goes with --lire"),
        (["--env", "box-close", "--lire", "--q-buffer", "q.npz"], "field 'q_buffer': --q-buffer goes with --cut success50"),
        (["--env", "box-close", "--lire", "--cut", "success50", "--runs", "3"],
         "field 'runs': --cut success50 is one SAC run's own 50 % point; got --runs 3"),
        (["--env", "box-close", "--lire", "--cut", "success50", "--steps", "5000"],
         "field 'max_steps': must be an integer of at least q x 100k = 800000 for box-close, got 5000"),
        (["--env", "box-close", "--lire", "--cut", "success50", "--q-buffer", str(tmp_path / "none.npz")],
         "none.npz: field 'q_buffer': file not found"),
        (["--env", "box-close", "--checkpoint-every", "500"],
         "--checkpoint-every and --checkpoint-dir only apply to --source sac, not --source scripted"),
        (["--env", "Pendulum-v1", "--checkpoint-dir", str(tmp_path)], "--checkpoint-dir needs --checkpoint-every"),
    ):  # fmt: skip
        assert main(["collect", *argv]) == 2
        err = capsys.readouterr().err
        assert message in err and len(err.strip().splitlines()) == 1, err
    assert not any(tmp_path.iterdir())


def test_lire_buffers_script_records_a_row_and_checks_the_fingerprint(tmp_path, monkeypatch, capsys):
    import importlib.util

    from sb3_pref.data.collect import lire, write_card
    from sb3_pref.data.collect.lire import lire_card
    from sb3_pref.envs.point import make_point_dataset

    monkeypatch.setattr(lire, "SUCCESS_WINDOW", 10)  # a 50 % point within the 20 episodes

    spec = importlib.util.spec_from_file_location("lire_buffers", ROOT / "benchmarks" / "analysis" / "lire_buffers.py")
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    monkeypatch.setattr(script, "CSV", tmp_path / "lire_buffers.csv")
    data = make_point_dataset(20, seed=0)
    data.metadata.update(env="box-close", seed=0)
    path = data.save(tmp_path / "b.npz")
    assert script.main(["record", str(path)]) == 2
    assert "no dataset card beside the buffer" in capsys.readouterr().err
    write_card(data, path)
    assert script.main(["record", str(path)]) == 2
    assert "the card has no 'lire' block (not made by sb3-pref collect --lire)" in capsys.readouterr().err
    assert not (tmp_path / "lire_buffers.csv").exists()
    data.metadata["params"] = {"sac": {"ent_coef": "auto_0.1", "learning_starts": 1000, "buffer_size": 9, "device": "cpu"},
                               "arithmetic": {"cpu_capability": "AVX2", "MKL_CBWR": "AVX2"}}
    write_card(data, path, collect_seconds=12.0, lire=lire_card(data, "box-close", 1))
    assert script.main(["record", str(path), "--machine", "EPYC"]) == 0
    assert script.main(["record", str(path), "--machine", "EPYC"]) == 0  # replaced, not added
    rows = script._read()
    assert len(rows) == 1 and rows[0]["fingerprint"] == data.fingerprint() and rows[0]["collect_seconds"] == "12"
    assert rows[0]["lire_transitions"] == "2400000" and rows[0]["lire_success_fraction"] == "0.08"
    assert rows[0]["sac"] == "ent_coef=auto_0.1 learning_starts=1000"  # what changes the data, not where it is kept
    assert rows[0]["success_window"] == "10" and rows[0]["arithmetic"] == "cpu_capability=AVX2 MKL_CBWR=AVX2"
    other = tmp_path / "other.csv"
    assert script.main(["--csv", str(other), "record", str(path)]) == 0 and len(script._read(other)) == 1
    assert script.main(["--csv", str(other), "table"]) == 0 and "| box-close | 8 |" in capsys.readouterr().out
    n = int(rows[0]["cut50_episodes"])
    assert int(np.cumsum(data.episode_lengths)[n - 1]) == int(rows[0]["success_50_step"])
    assert float(rows[0]["cut50_success_fraction"]) == pytest.approx(data.episode_successes[:n].mean(), abs=1e-4)
    assert script.main(["check", str(path)]) == 0
    # a success50 run that went on past q x 100k: its row, and the q row read off its card's q_cut
    from sb3_pref.data.collect.lire import _figures, prefix

    q_part = prefix(data, int(np.cumsum(data.episode_lengths)[4]))
    data.metadata.update(env="drawer-open")
    write_card(data, path, lire={**lire_card(data, "drawer-open", 1, "success50"), "q_cut": _figures(q_part),
                                 "success50_reached": True})  # fmt: skip
    assert script.main(["record", str(path), "--machine", "EPYC"]) == 0
    rows = {(r["env"], r["cut"]): r for r in script._read()}
    assert set(rows) == {("box-close", "q"), ("drawer-open", "success50"), ("drawer-open", "q")}
    s50, q = rows["drawer-open", "success50"], rows["drawer-open", "q"]
    assert s50["fingerprint"] == data.fingerprint() and s50["transitions"] == str(len(data))
    assert q["fingerprint"] == q_part.fingerprint() and q["transitions"] == str(len(q_part))
    assert q["success_50_step"] == "" and q["cut50_fingerprint"] == "" and q["collect_seconds"] == ""
    assert rows["box-close", "q"]["cut"] == "q"  # the rows of before keep their cut
    # recorded again, the q row stays (it is checked against the card's q_cut); a q_cut of other bytes is flagged
    capsys.readouterr()
    assert script.main(["record", str(path), "--machine", "EPYC"]) == 0
    assert "the run's first q x 100k transitions match the recorded q buffer" in capsys.readouterr().out
    write_card(data, path, lire={**lire_card(data, "drawer-open", 1, "success50"),
                                 "q_cut": _figures(prefix(data, int(np.cumsum(data.episode_lengths)[5]))),
                                 "success50_reached": True})  # fmt: skip
    assert script.main(["record", str(path), "--machine", "EPYC"]) == 1
    assert f"DIFFER from the recorded q buffer ({q_part.fingerprint()})" in capsys.readouterr().out
    assert {(r["env"], r["cut"]): r for r in script._read()}["drawer-open", "q"]["fingerprint"] == q_part.fingerprint()
    capsys.readouterr()
    assert script.main(["table"]) == 0
    lines = {line.split(" | ")[0][2:]: line for line in capsys.readouterr().out.splitlines()[2:]}
    assert list(lines) == list(script.LIRE_Q)
    assert lines["drawer-open"].startswith(f"| drawer-open | 1 | {len(q_part):,} | 300,000 | ")
    assert f"`{q_part.fingerprint()}` / `{data.fingerprint()}`" in lines["drawer-open"]
    assert lines["sweep"] == "| sweep | 7 | - | 2,100,000 | - | n/a | - | - | - / - |"
    assert script.main(["plot", str(tmp_path / "h.png")]) == 0  # one panel per task with a row, in LIRE_Q's order
    assert capsys.readouterr().out.strip() == f"{tmp_path / 'h.png'}: box-close, drawer-open"
    assert (tmp_path / "h.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert script.main(["--csv", str(tmp_path / "none.csv"), "plot", str(tmp_path / "n.png")]) == 2
    err = capsys.readouterr().err
    assert err.strip() == f"lire_buffers.py: error: {tmp_path / 'none.csv'}: no buffer of seed 0 in the CSV to plot"
    assert not (tmp_path / "n.png").exists()
    other = make_point_dataset(20, seed=1)
    other.metadata.update(env="box-close", seed=0)
    assert script.main(["check", str(other.save(tmp_path / "c.npz"))]) == 1
    assert "DIFFERS" in capsys.readouterr().out


def test_lire_buffer_writes_the_protocols_card_and_loads_it_back(tmp_path, monkeypatch, capsys):
    """lire_buffer end to end at a tiny scale (LIRE_UNIT 200 instead of 100k: q = 1 gives 200 steps)."""
    from sb3_pref.data.collect import card_path, lire

    monkeypatch.setattr(lire, "LIRE_UNIT", 200)
    monkeypatch.setenv("SB3_PREF_DATA", str(tmp_path / "data"))
    kw = {"env_kwargs": {"max_episode_steps": 50}, "sac_kwargs": dict(SAC, learning_starts=20), "progress": False}
    data = lire.lire_buffer("button-press-topdown", seed=2, checkpoint_every=100, verbose=False, **kw)
    path = tmp_path / "data" / "datasets" / "button-press-topdown" / "lire-q1-r1-s2.npz"
    assert path.is_file() and not path.with_name("lire-q1-r1-s2.ckpt").exists() and len(data) == 200
    card = json.loads(card_path(path).read_text())
    assert card["lire"]["steps_per_run"] == 200 and card["lire"]["fingerprint"] == data.fingerprint()
    assert card["lire"]["cut"] == "1 SAC run(s) instead of LiRE's 3" and "collect_seconds" in card
    assert card["params"]["sac"]["ent_coef"] == lire.LIRE_SAC["ent_coef"] == "auto_0.1"  # PEBBLE's start, unless given
    assert card["params"]["sac"]["batch_size"] == SAC["batch_size"]
    again = lire.lire_buffer("button-press-topdown", seed=2, checkpoint_every=100, verbose=True, **kw)
    assert again.fingerprint() == data.fingerprint() and "Loaded LiRE-style buffer" in capsys.readouterr().out


# point-reach with fixed 20-step episodes (no termination at success: MetaWorld-like) and a tiny SAC, whose seed-1
# run first has 2 successes in 5 episodes (the "50 % point" here: SUCCESS_TARGET 0.4, SUCCESS_WINDOW 5) at step
# S50; LIRE_UNIT is set so that q x 100k is BIG (past S50) or SMALL (before it)
# (ent_coef "auto": SB3's start of 1.0 over the protocol's LIRE_SAC, the run these step counts were read from)
POINT = {"env_kwargs": {"max_episode_steps": 20, "terminate_on_success": False},
         "sac_kwargs": dict(SAC, learning_starts=100, ent_coef="auto"), "progress": False, "verbose": False}  # fmt: skip
S50, BIG, SMALL = 580, 1000, 400


def _point_lire(monkeypatch, tmp_path, unit):
    from sb3_pref.data.collect import lire

    monkeypatch.setitem(lire.LIRE_Q, "point-reach", 1)
    monkeypatch.setattr(lire, "LIRE_UNIT", unit)
    monkeypatch.setattr(lire, "SUCCESS_TARGET", 0.4)
    monkeypatch.setattr(lire, "SUCCESS_WINDOW", 5)
    monkeypatch.setenv("SB3_PREF_DATA", str(tmp_path / "data"))
    return lire


def test_success50_cut_is_the_same_runs_prefix_or_runs_on_past_q(tmp_path, monkeypatch, capsys):
    """The success50 cut (our SAC's own 50 % point): when SAC reaches it before q x 100k, it is the prefix of the q
    cut of the same seed, collected (SAC runs to q x 100k, the later of the two) or derived from the q buffer; when
    after, the run goes on past q x 100k and its first q x 100k transitions are the q cut, bit for bit."""
    from sb3_pref.data.collect import card_path

    lire = _point_lire(monkeypatch, tmp_path, BIG)
    q_big = lire.lire_buffer("point-reach", seed=1, out=tmp_path / "q_big.npz", checkpoint_every=200, **POINT)
    at = lire.success_step(q_big)
    assert len(q_big) == BIG and at == S50
    s50 = lire.lire_buffer("point-reach", seed=1, cut="success50", out=tmp_path / "s50.npz", checkpoint_every=200,
                           **POINT)  # fmt: skip
    assert len(s50) == S50 and s50.fingerprint() == lire.prefix(q_big, S50).fingerprint()
    card = json.loads(card_path(tmp_path / "s50.npz").read_text())["lire"]
    assert card["cut_at"] == "success50" and card["success50_reached"] and card["success_50_step"] == S50
    assert card["q_cut"]["fingerprint"] == q_big.fingerprint() and card["success_window"] == 5
    assert card["run"] == {"steps": BIG, "episodes": BIG // 20, "file": "s50.run.npz"}
    run = OfflineDataset.load(tmp_path / "s50.run.npz")  # the whole run stays: the cut can move without SAC
    assert run.fingerprint() == q_big.fingerprint() and not (tmp_path / "s50.run.ckpt").exists()
    derived = lire.lire_buffer("point-reach", seed=1, cut="success50", q_buffer=tmp_path / "q_big.npz",
                               out=tmp_path / "derived.npz", **POINT)  # fmt: skip
    assert derived.fingerprint() == s50.fingerprint()
    again = lire.lire_buffer("point-reach", seed=1, cut="success50", q_buffer=tmp_path / "q_big.npz",
                             out=tmp_path / "derived.npz", force=True, **POINT)  # over a card with a lire block
    assert again.fingerprint() == s50.fingerprint()
    assert json.loads(card_path(tmp_path / "derived.npz").read_text())["lire"]["derived_from"] == str(tmp_path / "q_big.npz")
    protocol = {**POINT, "sac_kwargs": dict(SAC, learning_starts=100)}  # LIRE_SAC's ent_coef: not q_big's
    other_sac = r"made with other SAC settings \(ent_coef 'auto'; these runs use ent_coef 'auto_0.1'\)"
    with pytest.raises(DataError, match=other_sac):
        lire.lire_buffer("point-reach", seed=1, cut="success50", q_buffer=tmp_path / "q_big.npz",
                         out=tmp_path / "other.npz", **protocol)  # fmt: skip
    assert not (tmp_path / "other.npz").exists()

    lire = _point_lire(monkeypatch, tmp_path, SMALL)
    q_small = lire.prefix(q_big, SMALL)  # the q cut at SMALL: the same run's first SMALL transitions
    on = lire.lire_buffer("point-reach", seed=1, cut="success50", out=tmp_path / "on.npz", checkpoint_every=200,
                          **POINT)  # fmt: skip
    card = json.loads(card_path(tmp_path / "on.npz").read_text())["lire"]
    assert on.fingerprint() == s50.fingerprint() and card["q_cut"]["fingerprint"] == q_small.fingerprint()
    assert card["q_cut"]["transitions"] == SMALL and card["steps_per_run"] == SMALL
    q_small.metadata.update(env="point-reach", seed=1)
    from sb3_pref.data.collect import write_card

    write_card(q_small, q_small.save(tmp_path / "q_small.npz"), lire=lire.lire_card(q_small, "point-reach", 1))
    with pytest.raises(DataError, match="its SAC never reaches 50 % success within q x 100k"):
        lire.lire_buffer("point-reach", seed=1, cut="success50", q_buffer=tmp_path / "q_small.npz",
                         out=tmp_path / "x.npz", **POINT)  # fmt: skip
    with pytest.raises(DataError, match=r"not the q cut of one SAC run of point-reach with seed 2"):
        lire.lire_buffer("point-reach", seed=2, cut="success50", q_buffer=tmp_path / "q_small.npz",
                         out=tmp_path / "x.npz", **POINT)  # fmt: skip
    with pytest.raises(DataError, match=f"must be an integer of at least q x 100k = {SMALL} for point-reach, got 20"):
        lire.lire_buffer("point-reach", seed=1, cut="success50", max_steps=20, out=tmp_path / "x.npz", **POINT)
    assert not (tmp_path / "x.npz").exists()

    capsys.readouterr()
    short = lire.lire_buffer("point-reach", seed=1, cut="success50", max_steps=SMALL, out=tmp_path / "short.npz",
                             checkpoint_every=200, **{**POINT, "verbose": True})  # fmt: skip
    assert short.fingerprint() == q_small.fingerprint()
    assert f"SAC did not reach 40% success over 5 episodes in {SMALL} steps" in capsys.readouterr().out
    assert json.loads(card_path(tmp_path / "short.npz").read_text())["lire"]["success50_reached"] is False


def test_success50_collection_stopped_after_a_checkpoint_resumes_to_the_same_cut(tmp_path, monkeypatch):
    """Stopped at a checkpoint past its 50 % point but before q x 100k, the resumed run sees from the restored
    episodes that the point is behind it and stops at q x 100k: the cut of an uninterrupted run."""
    lire = _point_lire(monkeypatch, tmp_path, BIG)
    real_save = _die_after_save(monkeypatch, past=S50)
    with pytest.raises(_Killed):
        lire.lire_buffer("point-reach", seed=1, cut="success50", out=tmp_path / "k.npz", checkpoint_every=200, **POINT)
    monkeypatch.setattr(checkpoint, "save", real_save)
    resumed = lire.lire_buffer("point-reach", seed=1, cut="success50", out=tmp_path / "k.npz", checkpoint_every=200,
                               **POINT)  # fmt: skip
    plain = lire.lire_buffer("point-reach", seed=1, cut="q", out=tmp_path / "q.npz", **POINT)
    assert resumed.fingerprint() == lire.prefix(plain, S50).fingerprint()


def test_lire_buffers_check_reads_a_running_regeneration_at_its_checkpoint(tmp_path, monkeypatch, capsys):
    """lire_buffers.py check OUT.run.ckpt: a regeneration still running is compared, at its latest checkpoint, with
    the committed cuts its finished episodes cover (here the own 50 % cut at step 580, not yet the q cut at 1000)."""
    import importlib.util

    lire = _point_lire(monkeypatch, tmp_path, BIG)
    spec = importlib.util.spec_from_file_location("lire_buffers", ROOT / "benchmarks" / "analysis" / "lire_buffers.py")
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    rows_csv = tmp_path / "rows.csv"
    full = lire.lire_buffer("point-reach", seed=1, cut="success50", out=tmp_path / "full.npz", checkpoint_every=200,
                            **POINT)  # fmt: skip
    assert script.main(["--csv", str(rows_csv), "record", str(tmp_path / "full.npz")]) == 0
    capsys.readouterr()
    _die_after_save(monkeypatch, past=S50)
    with pytest.raises(_Killed):
        lire.lire_buffer("point-reach", seed=1, cut="success50", out=tmp_path / "k.npz", checkpoint_every=200, **POINT)
    folder = tmp_path / "k.run.ckpt"
    assert script.main(["--csv", str(rows_csv), "check", str(folder)]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out == [f"point-reach seed 1, own-50 % cut (580 transitions): fingerprint {full.fingerprint()} matches",
                   "point-reach seed 1, q cut (1,000 transitions): not reached yet (checkpoint at step 600)"]
    rows = script._read(rows_csv)
    for r in rows:
        r["fingerprint"] = "0" * 20 if r["cut"] == "success50" else r["fingerprint"]
    bad = tmp_path / "bad.csv"
    with open(bad, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=script.COLUMNS)
        w.writeheader()
        w.writerows(rows)
    assert script.main(["--csv", str(bad), "check", str(folder)]) == 1
    assert f"fingerprint {full.fingerprint()} DIFFERS from {'0' * 20}" in capsys.readouterr().out
    (folder / checkpoint.LATEST).unlink()
    assert script.main(["--csv", str(rows_csv), "check", str(folder)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("lire_buffers.py: error: ") and "no checkpoint (latest.json missing)" in err
    assert len(err.strip().splitlines()) == 1


def test_success50_collection_resumes_under_another_window_to_that_windows_cut(tmp_path, monkeypatch):
    """The stop settings are not the collection's: a run killed under one success window resumes under another (the
    steps before the stop are the same) and gives the cut a fresh run with the new window gives."""
    lire = _point_lire(monkeypatch, tmp_path, BIG)
    monkeypatch.setattr(lire, "SUCCESS_WINDOW", 4)
    real_save = _die_after_save(monkeypatch)
    with pytest.raises(_Killed):
        lire.lire_buffer("point-reach", seed=1, cut="success50", out=tmp_path / "w.npz", checkpoint_every=200, **POINT)
    assert json.loads((tmp_path / "w.run.ckpt" / checkpoint.LATEST).read_text())["settings"]["success_window"] == 4
    monkeypatch.setattr(checkpoint, "save", real_save)
    monkeypatch.setattr(lire, "SUCCESS_WINDOW", 5)
    resumed = lire.lire_buffer("point-reach", seed=1, cut="success50", out=tmp_path / "w.npz", checkpoint_every=200,
                               **POINT)  # fmt: skip
    plain = lire.lire_buffer("point-reach", seed=1, cut="q", out=tmp_path / "q.npz", **POINT)
    assert lire.success_step(plain) == S50 and resumed.fingerprint() == lire.prefix(plain, S50).fingerprint()


def test_lire_buffers_progress_reads_reach_and_move_per_block(capsys):
    """lire_buffers.py progress: per block, the closest hand-object and object-goal distances (MetaWorld's
    observation slots) and the success share; a non-MetaWorld buffer is refused in one line."""
    import importlib.util

    from sb3_pref.data import OfflineDataset
    from sb3_pref.envs.point import make_point_dataset

    spec = importlib.util.spec_from_file_location("lire_buffers", ROOT / "benchmarks" / "analysis" / "lire_buffers.py")
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    n, length = 4, 5
    obs = np.zeros((n * length, 39), np.float32)
    obs[:, 36:39] = 1.0  # the goal
    obs[:, 4:7] = 0.5  # the object, until episodes 2-3 move it onto the goal at their last step
    for e in range(n):
        obs[e * length: (e + 1) * length, 0:3] = [0.5 + 0.1 * (e + 1), 0.5, 0.5]  # the hand 0.1 (e + 1) from it
    obs[[2 * length - 1, 4 * length - 1], 0:7] = 1.0  # hand and object on the goal
    zeros = np.zeros(n * length, np.float32)
    data = OfflineDataset(obs, np.zeros((n * length, 4), np.float32), zeros + 1, obs.copy(), zeros.astype(bool),
                          zeros.astype(bool), np.isin(np.arange(n * length), [2 * length - 1, 4 * length - 1]),
                          np.arange(0, n * length + 1, length))  # fmt: skip
    lines = script.progress(data, block=2).splitlines()
    assert lines[2] == "| 1-2 | 0.050 | 0.433 | 5 | 0.50 |"  # medians of (0.1, 0) and (0.866, 0)
    assert lines[3] == "| 3-4 | 0.150 | 0.433 | 5 | 0.50 |" and len(lines) == 4
    with pytest.raises(DataError, match="expected MetaWorld's 39-dim observations, got 4"):
        script.progress(make_point_dataset(3, seed=0))


def test_peek_reads_a_running_collections_episodes_and_entropy_coefficient(tmp_path, monkeypatch, capsys):
    """checkpoint.peek (and lire_buffers.py progress on a checkpoint folder) on a collection stopped after its first
    checkpoint: the finished episodes are the first episodes of the uninterrupted buffer, and the entropy
    coefficient is SAC's at that step."""
    import importlib.util

    import torch

    kw = {"n_steps": 200, "seed": 1, "progress": False, "verbose": False, "env_kwargs": {"max_episode_steps": 50},
          "sac_kwargs": dict(SAC, learning_starts=20, ent_coef="auto_0.1")}  # fmt: skip
    real_save = _collect_until_first_checkpoint(monkeypatch, tmp_path, kw)
    monkeypatch.setattr(checkpoint, "save", real_save)
    full = collect_dataset("button-press-topdown", "sac", out=tmp_path / "p.npz", **kw)
    folder = tmp_path / "ck" / "seed_1"
    step, episodes, ent = checkpoint.peek(folder)
    assert step == 100 and len(episodes) == 2
    for i, ep in enumerate(episodes):
        a, b = full.episode_starts[i], full.episode_starts[i + 1]
        assert np.array_equal(ep["observations"], full.observations[a:b])
        assert np.array_equal(ep["rewards"].astype(np.float32), full.rewards[a:b])
    saved = torch.load(folder / "ckpt_100" / "weights.pt", weights_only=True)["log_ent_coef"]
    assert ent == pytest.approx(float(saved.exp())) and ent != pytest.approx(0.1)  # learnt from 0.1 over 80 updates

    spec = importlib.util.spec_from_file_location("lire_buffers", ROOT / "benchmarks" / "analysis" / "lire_buffers.py")
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    assert script.main(["progress", str(folder), "--block", "1"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0] == f"checkpoint at step 100: 2 finished episodes; SAC's entropy coefficient {ent:.4g}"
    assert out[3].startswith("| 1-1 |") and out[4].startswith("| 2-2 |") and len(out) == 5
    with pytest.raises(DataError, match="no checkpoint"):
        checkpoint.peek(tmp_path)

    # values: the critics of the checkpoint (not fresh ones) against the discounted return-to-go of each block
    table = script.critic_values(folder, "button-press-topdown", n_blocks=2, block=1, every=10).splitlines()
    assert table[0] == f"checkpoint at step 100; SAC's entropy coefficient {ent:.4g}" and len(table) == 5
    r = full.rewards[full.episode_starts[1]:full.episode_starts[2]].astype(np.float64)
    to_go = [sum(0.99 ** k * x for k, x in enumerate(r[i:])) for i in range(0, len(r), 10)]
    q_cell, g_cell = table[4].split(" | ")[1:3]
    assert table[4].startswith("| 2-2 |") and float(g_cell) == pytest.approx(np.mean(to_go), abs=0.05)
    from stable_baselines3 import SAC as SB3SAC

    from sb3_pref.envs.make import make_env

    fresh = SB3SAC("MlpPolicy", make_env("button-press-topdown"), buffer_size=1, policy_kwargs=SAC["policy_kwargs"])
    obs = torch.as_tensor(episodes[1]["observations"][::10], dtype=torch.float32)
    act = torch.as_tensor(episodes[1]["actions"][::10], dtype=torch.float32)
    with torch.no_grad():
        untrained = float(torch.min(*fresh.critic(obs, act)).mean())
    assert np.isfinite(float(q_cell)) and abs(float(q_cell) - untrained) > 0.05
    with pytest.raises(DataError, match="2 finished episodes at step 100, fewer than a block of 20"):
        script.critic_values(folder, "button-press-topdown")


def test_arithmetic_pins_are_recorded_and_a_resume_under_other_pins_is_refused(tmp_path, monkeypatch):
    """pins.sh exports precision.ARITHMETIC_PINS; a SAC card records the pins set, and a checkpoint made under one
    set of code paths does not resume under another (the bytes would mix two arithmetics)."""
    import shlex

    from sb3_pref.precision import ARITHMETIC_PINS

    exported = {}
    for line in (ROOT / "benchmarks" / "checks" / "pins.sh").read_text().splitlines():
        if line.startswith("export "):
            exported.update(word.partition("=")[::2] for word in shlex.split(line)[1:])
    assert {k: exported[k] for k in ARITHMETIC_PINS} == ARITHMETIC_PINS
    for key in ARITHMETIC_PINS:
        monkeypatch.delenv(key, raising=False)
    monkeypatch.setenv("MKL_CBWR", "AVX2")  # recorded as set; it acts only before MKL loads
    real_save = _die_after_save(monkeypatch)
    kw = {"checkpoint_every": EVERY, "checkpoint_dir": tmp_path / "ck"}
    with pytest.raises(_Killed):
        _collect(tmp_path / "a.npz", **kw)
    monkeypatch.setattr(checkpoint, "save", real_save)
    monkeypatch.delenv("MKL_CBWR")
    with pytest.raises(DataError, match=r"the checkpoint is of another collection \(differs in arithmetic\)"):
        _collect(tmp_path / "a.npz", **kw)
    monkeypatch.setenv("MKL_CBWR", "AVX2")
    data = _collect(tmp_path / "a.npz", **kw)
    import torch

    capability = str(torch.backends.cpu.get_cpu_capability())
    from sb3_pref.precision import cpu_vendor

    assert data.metadata["params"]["arithmetic"] == {"cpu_vendor": cpu_vendor(), "cpu_capability": capability,
                                                     "MKL_CBWR": "AVX2"}  # fmt: skip


def test_lire_protocol_sets_box_closes_learning_rate_and_the_user_overrides_it(tmp_path, monkeypatch):
    """LIRE_SAC_TASK: box-close's SAC at a learning rate of 1e-4 over LIRE_SAC; sac_kwargs still overrides it."""
    from sb3_pref.data.collect import lire

    monkeypatch.setattr(lire, "LIRE_UNIT", 25)  # q = 8: 200 steps
    kw = {"env_kwargs": {"max_episode_steps": 50}, "progress": False, "verbose": False}
    data = lire.lire_buffer("box-close", seed=0, out=tmp_path / "b.npz", sac_kwargs=dict(SAC), **kw)
    sac = data.metadata["params"]["sac"]
    assert sac["learning_rate"] == lire.LIRE_SAC_TASK["box-close"]["learning_rate"] == 1e-4
    assert sac["ent_coef"] == "auto_0.1"
    other = lire.lire_buffer("box-close", seed=0, out=tmp_path / "o.npz", sac_kwargs={**SAC, "learning_rate": 3e-4}, **kw)
    assert other.metadata["params"]["sac"]["learning_rate"] == 3e-4 and other.fingerprint() != data.fingerprint()


def test_sac_long_horizon_check_runs_the_three_models_from_a_checkpoint(tmp_path, monkeypatch, capsys):
    """benchmarks/checks/sac_long_horizon.py: from a collection's checkpoint, the fused model starts on SB3's step
    (a distance at fp32 rounding after one update) and the table has a row per --every updates."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("slh", ROOT / "benchmarks" / "checks" / "sac_long_horizon.py")
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    assert script.main([str(tmp_path / "none")]) == 2
    assert "no checkpoint (latest.json missing)" in capsys.readouterr().err
    _die_after_save(monkeypatch)
    with pytest.raises(_Killed):
        _collect(tmp_path / "a.npz", checkpoint_every=EVERY, checkpoint_dir=tmp_path / "ck")
    folder = tmp_path / "ck" / "seed_3"
    assert script.main([str(folder), "--steps", "4", "--every", "2", "--batch-size", "16"]) == 0
    rows = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| ") and line[2].isdigit()]
    assert [r.split(" | ")[0] for r in rows] == ["| 1", "| 2", "| 4"]
    fused_first = float(rows[0].split(" | ")[1])
    assert fused_first < 1e-6  # one update apart from SB3's: fp32 rounding


def test_a_differing_fingerprint_names_the_vendor_when_the_buffer_was_made_on_another(capsys):
    """MKL honours MKL_CBWR=AVX2 on Intel CPUs only: a buffer made on an EPYC does not regenerate on a Xeon, and the
    check says so rather than blaming the pins (rows from before cpu_vendor was recorded: read off their machine)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("lire_buffers", ROOT / "benchmarks" / "analysis" / "lire_buffers.py")
    lb = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(lb)
    pins = "cpu_capability=AVX2 MKL_CBWR=AVX2"
    epyc = {"machine": "AMD EPYC (AVX2 only), 1 thread", "arithmetic": pins}
    xeon = {"cpu_vendor": "GenuineIntel", "cpu_capability": "AVX2", "MKL_CBWR": "AVX2"}
    lb._arithmetic_hint(epyc, xeon, "buffer")
    assert capsys.readouterr().out == (
        "  the CPU vendors differ (the committed row's: AuthenticAMD; this buffer's: GenuineIntel): MKL takes its "
        "MKL_CBWR=AVX2 branch on Intel CPUs only (its AUTO branch elsewhere), so the pinned bytes differ between "
        "vendors (docs/analysis/cross-cpu-bytes.md)\n")
    amd = {**xeon, "cpu_vendor": "AuthenticAMD"}
    lb._arithmetic_hint(epyc, {**amd, "MKL_CBWR": "COMPATIBLE"}, "buffer")  # one vendor, other pins: the pins named
    assert capsys.readouterr().out == (
        f"  the committed row's arithmetic: {pins}; this buffer's: cpu_vendor=AuthenticAMD cpu_capability=AVX2 "
        "MKL_CBWR=COMPATIBLE (source benchmarks/checks/pins.sh before collecting)\n")
    lb._arithmetic_hint({"machine": "", "arithmetic": lb._cell(amd)}, amd, "buffer")  # nothing to blame: silent
    assert capsys.readouterr().out == ""


def test_a_resumed_collections_bar_counts_only_its_own_steps_in_the_rate():
    """Resumed at step 100,000 of 1,000,000, the bar starts there, and its rate and time left come from the steps
    this process made (before, the resumed steps entered the rate as one burst: 1,571 steps/s for a SAC run of 65)."""
    import io

    from tqdm import tqdm

    from sb3_pref.data.collect.rollouts import _resume_bar

    out = io.StringIO()
    bar = tqdm(total=1_000_000, file=out, mininterval=0, unit="step")
    _resume_bar(bar, 100_000)
    assert bar.n == 100_000 and bar.initial == 100_000
    assert bar.format_dict["rate"] is None  # no burst of 100,000 steps in the smoothed rate
    bar.n = 100_650  # ten seconds in, 650 new steps
    meter = {**bar.format_dict, "elapsed": 10.0}
    line = tqdm.format_meter(**meter)
    assert "100650/1000000" in line and "65.00step/s" in line and "3:50:36" in line  # 899,350 steps left at 65/s
    bar.close()
