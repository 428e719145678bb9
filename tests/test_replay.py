"""A dataset's action record (sb3_pref.data.collect.replay): exported, it rebuilds the same arrays by stepping the
env; a record that does not replay to them, or bad input, fails in one line before anything is written."""

from __future__ import annotations

import json

import numpy as np
import pytest

from sb3_pref.commands.main import main
from sb3_pref.data import OfflineDataset
from sb3_pref.data.collect import collect_dataset
from sb3_pref.data.collect.replay import FORMAT, export_actions, read_actions, replay_actions
from sb3_pref.data.dataset import _write_npz
from sb3_pref.utils import DataError

SAC = {"policy_kwargs": {"net_arch": [32, 32]}, "batch_size": 32, "learning_starts": 50}
ARRAYS = ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts", "episode_starts",
          "successes")  # fmt: skip


@pytest.fixture(scope="module")
def sac_data(tmp_path_factory):
    """A tiny SAC run on a MetaWorld task (SAC's actions, episodes reset from the env's RNG)."""
    out = tmp_path_factory.mktemp("sac") / "sac.npz"
    collect_dataset("button-press-topdown", "sac", n_steps=300, seed=3, out=out, progress=False, verbose=False,
                    sac_kwargs=dict(SAC), env_kwargs={"max_episode_steps": 100})  # fmt: skip
    return out


def _same(a: OfflineDataset, b: OfflineDataset) -> None:
    for name in ARRAYS:
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


def test_a_sac_runs_record_replays_to_the_same_arrays_and_card(sac_data, tmp_path):
    data = OfflineDataset.load(sac_data)
    record = export_actions(sac_data, tmp_path / "rec.npz")
    got = read_actions(record)
    assert got["fingerprint"] == data.fingerprint() and got["actions"].dtype == np.float32
    assert got["episode_lengths"].tolist() == [100, 100, 100]
    assert record.stat().st_size < sac_data.stat().st_size / 2
    rebuilt = replay_actions(record, tmp_path / "re.npz", progress=False, verbose=False)
    _same(rebuilt, data)
    again = OfflineDataset.load(tmp_path / "re.npz")
    _same(again, data)
    assert {k: v for k, v in again.metadata.items() if k != "name"} == {k: v for k, v in data.metadata.items() if k != "name"}
    card = json.loads((tmp_path / "re.card.json").read_text())
    old = json.loads(sac_data.with_name("sac.card.json").read_text())
    assert card["replayed_from"] == "rec.npz" and card["collect_seconds"] == old["collect_seconds"]
    assert export_actions(sac_data, tmp_path / "rec2.npz").read_bytes() == record.read_bytes()  # same bytes


def test_physics_states_are_rebuilt_too(tmp_path):
    out = tmp_path / "w.npz"
    data = collect_dataset("walker-walk", "policy", n_episodes=2, seed=1, out=out, progress=False, verbose=False,
                           env_kwargs={"max_episode_steps": 30})  # fmt: skip
    assert data.physics_states is not None
    rebuilt = replay_actions(export_actions(out, tmp_path / "w.rec.npz"), progress=False, verbose=False)
    _same(rebuilt, data)
    np.testing.assert_array_equal(rebuilt.physics_states, data.physics_states)


def _rewrite(path, out, **changes):
    with np.load(path) as npz:
        arrays = {k: npz[k] for k in npz.files}
    arrays.update(changes)
    for key in [k for k, v in changes.items() if v is None]:
        del arrays[key]
    _write_npz(out, arrays)
    return out


def test_a_record_that_does_not_replay_names_the_first_episode_and_writes_nothing(sac_data, tmp_path):
    record = export_actions(sac_data, tmp_path / "rec.npz")
    actions = read_actions(record)["actions"].copy()
    actions[150] = -actions[150]  # episode 1
    bad = _rewrite(record, tmp_path / "bad.npz", actions=actions)
    fp = read_actions(record)["fingerprint"]
    with pytest.raises(DataError) as err:
        replay_actions(bad, tmp_path / "x.npz", progress=False, verbose=False)
    msg = str(err.value)
    assert msg.startswith(f"{bad}: replaying the actions does not give the recorded dataset (episode 1 of 3 is the "
                          "first that differs; fingerprint ")  # fmt: skip
    assert f"against {fp}): this env's steps depend on more than its state and the action here" in msg
    assert not (tmp_path / "x.npz").exists()


def test_bad_records_and_datasets_fail_in_one_line(sac_data, tmp_path, capsys):
    record = export_actions(sac_data, tmp_path / "rec.npz")
    with pytest.raises(DataError) as err:
        export_actions(sac_data, record)
    assert str(err.value) == f"{record}: already exists; pass --force to overwrite it"
    (tmp_path / "taken.npz").write_bytes(b"mine")
    with pytest.raises(DataError, match=r"taken.npz: already exists; pass --force to overwrite it"):
        replay_actions(record, tmp_path / "taken.npz", progress=False)
    assert (tmp_path / "taken.npz").read_bytes() == b"mine"
    cases = {
        "missing": (None, "file not found"),
        "nokey": (_rewrite(record, tmp_path / "nokey.npz", card=None),
                  "field 'card': missing keys ['card']; not an action record (sb3-pref actions export)"),
        "format": (_rewrite(record, tmp_path / "fmt.npz", format=np.asarray("other 9")),
                   f"field 'format': format 'other 9'; this version reads '{FORMAT}'"),
        "nan": (_rewrite(record, tmp_path / "nan.npz", actions=np.full((300, 4), np.nan, np.float32)),
                "field 'actions': holds 1200 non-finite values"),
        "lengths": (_rewrite(record, tmp_path / "len.npz", episode_lengths=np.array([100, 100])),
                    "field 'episode_lengths': must be positive and sum to the 300 actions (got 2 lengths summing to 200)"),
        "shape": (_rewrite(record, tmp_path / "shape.npz", actions=np.zeros((300, 3), np.float32)),
                  "field 'actions': actions of shape (3,), but button-press-topdown's action space is (4,)"),
    }
    for name, (path, message) in cases.items():
        path = path or tmp_path / "none.npz"
        with pytest.raises(DataError) as err:
            replay_actions(path, progress=False, verbose=False)
        assert str(err.value) == f"{path}: {message}", name
    data = OfflineDataset.load(sac_data)
    data.metadata["run_seeds"] = [0, 1, 2]
    multi = data.save(tmp_path / "multi.npz")
    with pytest.raises(DataError) as err:
        export_actions(multi, tmp_path / "m.rec.npz")
    assert str(err.value) == f"{multi}: field 'run_seeds': holds 3 SAC runs, each from its own seed; export each run"
    assert not (tmp_path / "m.rec.npz").exists()
    # the command line: one line, exit 2
    assert main(["actions", "replay", str(tmp_path / "none.npz"), "--out", str(tmp_path / "o.npz")]) == 2
    assert capsys.readouterr().err == f"sb3-pref actions: error: {tmp_path / 'none.npz'}: file not found\n"


def test_the_command_line_exports_and_replays(sac_data, tmp_path, capsys):
    fp = OfflineDataset.load(sac_data).fingerprint()
    rec, out = tmp_path / "r.npz", tmp_path / "d.npz"
    assert main(["actions", "export", str(sac_data), str(rec)]) == 0
    assert capsys.readouterr().out == (f"Wrote {rec}: 300 actions in 3 episodes of button-press-topdown (seed 3), "
                                       f"fingerprint {fp}\n")  # fmt: skip
    assert main(["actions", "replay", str(rec), "--out", str(out), "--no-progress"]) == 0
    assert capsys.readouterr().out.splitlines()[0] == f"Wrote {out}: {rec} replayed, fingerprint {fp} matches"
    assert OfflineDataset.load(out).fingerprint() == fp
    assert main(["actions", "replay", str(rec), "--out", str(out), "--no-progress"]) == 2
    assert capsys.readouterr().err == f"sb3-pref actions: error: {out}: already exists; pass --force to overwrite it\n"
    assert main(["actions", "replay", str(rec), "--out", str(out), "--no-progress", "--force"]) == 0


# ---------------------------------------------------------------------------------------------- packed checkpoints
def _collect_until(monkeypatch, tmp_path, kw, past: int):
    """The collection into tmp_path/m.npz (checkpoints in tmp_path/ck), stopped right after its first checkpoint
    past step ``past``, as a kill there would."""
    from sb3_pref.data.collect import checkpoint
    from test_collect_resume import _die_after_save, _Killed  # tests/ is on sys.path

    real_save = _die_after_save(monkeypatch, past)
    with pytest.raises(_Killed):
        collect_dataset("button-press-topdown", "sac", out=tmp_path / "m.npz", checkpoint_every=100,
                        checkpoint_dir=tmp_path / "ck", **kw)  # fmt: skip
    monkeypatch.setattr(checkpoint, "save", real_save)


def test_a_packed_checkpoint_unpacks_on_a_fresh_folder_and_resumes_bit_identically(tmp_path, monkeypatch, capsys):
    import shutil

    from sb3_pref.data.collect import portable

    env_kwargs = {"max_episode_steps": 50}
    kw = {"n_steps": 300, "seed": 1, "progress": False, "verbose": False, "env_kwargs": env_kwargs,
          "sac_kwargs": dict(SAC, learning_starts=20)}  # fmt: skip
    ck, pk = tmp_path / "ck" / "seed_1", tmp_path / "pk"
    _collect_until(monkeypatch, tmp_path, kw, past=0)  # a checkpoint at step 100
    portable.pack(ck, pk)
    first = (pk / "actions_0_100.npz").read_bytes()
    ckpt_bytes = sum(p.stat().st_size for p in (ck / "ckpt_100").iterdir())
    assert (pk / "actions_0_100.npz").stat().st_size + (pk / "small.npz").stat().st_size < ckpt_bytes / 20
    _collect_until(monkeypatch, tmp_path, kw, past=100)  # resumed, and stopped again after step 200's checkpoint
    assert main(["actions", "pack", str(ck), str(pk)]) == 0  # a new chunk for steps 100-200
    assert capsys.readouterr().out.startswith(f"Packed {ck} (step 200) into {pk}: ")
    manifest = portable.read_manifest(pk)
    assert [(c["start"], c["stop"]) for c in manifest["action_chunks"]] == [(0, 100), (100, 200)]
    assert (pk / "actions_0_100.npz").read_bytes() == first and manifest["step"] == 200
    shutil.rmtree(tmp_path / "ck")  # a fresh machine: only the pack is left
    assert main(["actions", "unpack", str(pk), str(ck)]) == 0
    assert capsys.readouterr().out == f"Rebuilt {ck / 'ckpt_200'} from {pk}: every array matches the packed run's\n"
    resumed = collect_dataset("button-press-topdown", "sac", out=tmp_path / "m.npz", checkpoint_every=100,
                              checkpoint_dir=tmp_path / "ck", **kw)  # fmt: skip
    plain = collect_dataset("button-press-topdown", "sac", out=tmp_path / "p.npz", **kw)
    assert resumed.fingerprint() == plain.fingerprint() and len(resumed) == 300


def test_bad_packs_are_refused_before_anything_is_written(tmp_path, monkeypatch, capsys):
    import shutil

    from sb3_pref.data.collect import portable

    env_kwargs = {"max_episode_steps": 50}
    kw = {"n_steps": 300, "seed": 1, "progress": False, "verbose": False, "env_kwargs": env_kwargs,
          "sac_kwargs": dict(SAC, learning_starts=20)}  # fmt: skip
    ck, pk = tmp_path / "ck" / "seed_1", tmp_path / "pk"
    _collect_until(monkeypatch, tmp_path, kw, past=0)
    portable.pack(ck, pk)
    with pytest.raises(DataError) as err:
        portable.unpack(pk, ck)
    assert str(err.value) == f"{ck}: field 'checkpoint_dir': already holds a checkpoint; pass --force to replace it"
    wrong = tmp_path / "wrong"  # packed with the wrong make_env arguments: 50-step episodes that do not time out
    shutil.copytree(pk, wrong)
    manifest = json.loads((wrong / "manifest.json").read_text())
    manifest["settings"]["env_kwargs"] = {"max_episode_steps": 60}
    (wrong / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(DataError) as err:
        portable.unpack(wrong, tmp_path / "w")
    assert str(err.value) == (f"{wrong}: the rebuilt rb_dones differs from the packed run's: this env's steps depend "
                              "on more than its state and the action here (another CPU's arithmetic, or another "
                              "version of the env)")  # fmt: skip
    assert not (tmp_path / "w").exists()
    (wrong / "actions_0_100.npz").write_bytes(b"changed")
    with pytest.raises(DataError) as err:
        portable.unpack(wrong, tmp_path / "w")
    assert str(err.value) == f"{wrong}: actions_0_100.npz is missing or changed (SHA-256 mismatch)"
    other = tmp_path / "other"  # another collection (seed 2) into the same pack folder
    _collect_until(monkeypatch, other, {**kw, "seed": 2}, past=0)
    with pytest.raises(DataError) as err:
        portable.pack(other / "ck" / "seed_2", pk)
    assert str(err.value) == f"{pk}: holds a pack of another collection; pack into an empty folder or pass --force"
    assert main(["actions", "unpack", str(tmp_path / "none"), str(tmp_path / "x")]) == 2
    assert capsys.readouterr().err == (f"sb3-pref actions: error: {tmp_path / 'none'}: no manifest.json (not a packed "
                                       "checkpoint)\n")  # fmt: skip
    assert not (tmp_path / "x").exists()
