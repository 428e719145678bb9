"""Foreign preference-label files: LiRE text and ranked lists, Uni-RLHF, Preference Transformer."""

from __future__ import annotations

import pickle

import numpy as np
import pytest

from sb3_pref.data import OfflineDataset, PreferenceDataset
from sb3_pref.data.label_formats import load_lire_rlt, load_lire_txt, load_pt, load_uni_rlhf
from sb3_pref.utils import DataError

EP_LEN = 50


@pytest.fixture(scope="module")
def ds() -> OfflineDataset:
    """Six 50-step episodes (rows 0..299); episode k starts at row 50 k."""
    rng = np.random.default_rng(0)
    n = 6 * EP_LEN
    timeouts = np.zeros(n, dtype=bool)
    timeouts[EP_LEN - 1 :: EP_LEN] = True
    return OfflineDataset.from_d4rl(
        {
            "observations": rng.normal(size=(n, 4)),
            "actions": rng.normal(size=(n, 2)),
            "rewards": rng.random(n),
            "terminals": np.zeros(n),
            "timeouts": timeouts,
        }
    )


def pairs_of(p: PreferenceDataset) -> list[tuple[int, int, int, int, float]]:
    return [
        (int(a), int(b), int(c), int(d), float(m))
        for a, b, c, d, m in zip(p.episode_1, p.start_1, p.episode_2, p.start_2, p.mu, strict=True)
    ]


def dump(path, obj):
    with open(path, "wb") as fh:
        pickle.dump(obj, fh)
    return path


# ---------------------------------------------------------------------- LiRE text
def test_lire_txt_labels_and_locations(tmp_path, ds):
    path = tmp_path / "_Independent.txt"
    path.write_text("0 60 1\n# a comment\n\n125\t210\t2\n275, 3 3\n")
    p = PreferenceDataset.from_lire_txt(path, ds)
    # Row 60 = episode 1 step 10; 125 = ep 2 step 25; 210 = ep 4 step 10; 275 = ep 5 step 25.
    assert pairs_of(p) == [(0, 0, 1, 10, 0.0), (2, 25, 4, 10, 0.5), (5, 25, 0, 3, 1.0)]
    assert p.dataset is ds and p.segment_length == 25
    assert set(p.source) == {"lire_txt"} and p.metadata["path"] == str(path)
    # The rows really are the segments' first rows.
    i1, _ = p.indices()
    np.testing.assert_array_equal(i1[:, 0], [0, 125, 275])


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("0 60 4\n", r"field 'label': line 1: label 4 is not 1 \(first better\), 2 \(tie\) or 3 \(second better\)"),
        ("0 60 1\n0 300 1\n", r"field 'idx2': line 2: start row 300 is out of range \[0, 300\)"),
        (
            "0 60 1\n30 60 1\n",
            r"field 'idx1': line 2: a 25-step segment from row 30 runs past the end of episode 0 \(rows 0..49\)",
        ),
        ("0 60\n", r"field 'line': line 1: expected 'idx1 idx2 label', got '0 60'"),
        ("0 x 1\n", r"field 'idx2': line 1: 'x' is not an integer"),
        ("# nothing\n", "holds no labeled pairs"),
    ],
)
def test_lire_txt_errors(tmp_path, ds, text, match):
    path = tmp_path / "labels.txt"
    path.write_text(text)
    with pytest.raises(DataError, match=r"labels\.txt: " + match):
        load_lire_txt(path, ds)


def test_lire_txt_missing_file(tmp_path, ds):
    with pytest.raises(DataError, match=r"absent\.txt: file not found"):
        load_lire_txt(tmp_path / "absent.txt", ds)


# ---------------------------------------------------------------------- LiRE ranked list
def test_lire_rlt_all_pairs_across_groups_and_ties_within(tmp_path, ds):
    path = tmp_path / "_RLT_0.txt"
    path.write_text("0 [0]\n1 [60, 110]\n2 [205]\n")
    p = PreferenceDataset.from_lire_rlt(path, ds)
    # 4 segments -> 6 pairs; the better one is always second.
    assert sorted(pairs_of(p)) == sorted(
        [
            (0, 0, 1, 10, 1.0),
            (0, 0, 2, 10, 1.0),
            (0, 0, 4, 5, 1.0),
            (1, 10, 2, 10, 0.5),
            (1, 10, 4, 5, 1.0),
            (2, 10, 4, 5, 1.0),
        ]
    )
    no_ties = load_lire_rlt(path, ds, include_ties=False)
    assert len(no_ties) == 5 and np.all(no_ties.mu == 1.0)


def test_lire_rlt_without_group_index_and_several_lists(tmp_path, ds):
    a = tmp_path / "_RLT_0.txt"
    b = tmp_path / "_RLT_1.txt"
    a.write_text("[0, 60]\n[110]\n")  # LiRE's own reader uses line order only
    b.write_text("0 [255]\n1 [150]\n")
    p = load_lire_rlt([a, b], ds)
    assert sorted(pairs_of(p)) == sorted([(0, 0, 1, 10, 0.5), (0, 0, 2, 10, 1.0), (1, 10, 2, 10, 1.0), (5, 5, 3, 0, 1.0)])
    assert p.metadata["path"] == [str(a), str(b)]


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("1 [0]\n0 [60]\n", r"field 'group': line 2: group index 0 after 1; groups must be listed worst first"),
        ("0 [0]\n1 [60, abc]\n", r"field 'start': line 2: 'abc' is not an integer start row"),
        ("0 [0]\n1 60\n", r"field 'line': line 2: expected 'g \[start, start, ...\]'"),
        ("0 [0]\n1 [40]\n", r"field 'start': line 2: a 25-step segment from row 40 runs past the end of episode 0"),
        ("0 [0]\n", r"holds 1 segment\(s\); a ranked list needs at least two"),
    ],
)
def test_lire_rlt_errors(tmp_path, ds, text, match):
    path = tmp_path / "rlt.txt"
    path.write_text(text)
    with pytest.raises(DataError, match=r"rlt\.txt: " + match):
        load_lire_rlt(path, ds)


# ---------------------------------------------------------------------- Uni-RLHF / Clean-Offline-RLHF
def test_uni_rlhf_dict_pickle(tmp_path, ds):
    path = dump(
        tmp_path / "labels.pkl",
        {
            "indices_1": np.array([0, 100, 205], dtype=np.int32),
            "indices_2": np.array([60, 250, 5]),
            "human_label": np.array([0, 1, -1]),
        },
    )
    p = PreferenceDataset.from_uni_rlhf(path, ds)
    assert pairs_of(p) == [(0, 0, 1, 10, 0.0), (2, 0, 5, 0, 1.0), (4, 5, 0, 5, 0.5)]
    assert set(p.source) == {"uni_rlhf"}
    last_two = load_uni_rlhf(path, ds, n_queries=2)
    assert pairs_of(last_two) == pairs_of(p)[1:]


def test_uni_rlhf_folder_layout(tmp_path, ds):
    """Clean-Offline-RLHF writes three pickles sharing a suffix; scripted ones hold (N, 2) one-hot labels."""
    folder = tmp_path / "hopper-medium-replay-v2_fake_labels"
    folder.mkdir()
    suffix = "_domain_mujoco_env_hopper-medium-replay-v2_num_3_len_25_abc.pkl"
    dump(folder / f"indices_1{suffix}", np.array([0, 100, 205]))
    dump(folder / f"indices_2{suffix}", np.array([60, 250, 5]))
    dump(folder / f"fake_label{suffix}", np.array([[1.0, 0.0], [0.0, 1.0], [0.5, 0.5]]))
    p = load_uni_rlhf(folder, ds)
    np.testing.assert_array_equal(p.mu, [0.0, 1.0, 0.5])
    np.testing.assert_array_equal(p.start_2, [10, 0, 5])


@pytest.mark.parametrize(
    ("data", "match"),
    [
        ({"indices_1": [0], "indices_2": [60]}, r"field 'human_label': missing; found keys \['indices_1', 'indices_2'\]"),
        (
            {"indices_1": [0, 1], "indices_2": [60, 61], "human_label": [0, 2]},
            r"field 'human_label': entry 1: label 2.0 is not one of 0, 1, -1.0",
        ),
        (
            {"indices_1": [0.0, np.nan], "indices_2": [60, 61], "human_label": [0, 1]},
            r"field 'indices_1': contains NaN or inf",
        ),
        (
            {"indices_1": [0, 1.5], "indices_2": [60, 61], "human_label": [0, 1]},
            r"field 'indices_1': entry 1: 1.5 is not a whole row index",
        ),
        (
            {"indices_1": [0, 1], "indices_2": [60, 999], "human_label": [0, 1]},
            r"field 'indices_2': entry 1: start row 999 is out of range",
        ),
        (
            {"indices_1": [0, 1], "indices_2": [60], "human_label": [0, 1]},
            r"field 'human_label': columns have different lengths",
        ),
        (
            {"indices_1": [0], "indices_2": [60], "human_label": [[0.7, 0.7]]},
            r"field 'human_label': entry 0: \[0.7, 0.7\] is not a probability pair",
        ),
    ],
)
def test_uni_rlhf_errors(tmp_path, ds, data, match):
    path = dump(tmp_path / "bad.pkl", {k: np.asarray(v) for k, v in data.items()})
    with pytest.raises(DataError, match=r"bad\.pkl: " + match):
        load_uni_rlhf(path, ds)


def test_uni_rlhf_folder_missing_a_file(tmp_path, ds):
    dump(tmp_path / "indices_1_x.pkl", np.array([0]))
    dump(tmp_path / "human_label_x.pkl", np.array([0]))
    with pytest.raises(DataError, match=r"field 'indices_2': no file starting with 'indices_2'"):
        load_uni_rlhf(tmp_path, ds)


# ---------------------------------------------------------------------- Preference Transformer
def test_pt_folder_as_shipped(tmp_path, ds):
    """PT ships human_label/<env>/{indices_num*, indices_2_num*, label_human}: three pickles of arrays."""
    folder = tmp_path / "hopper-medium-replay-v2"
    folder.mkdir()
    dump(folder / "indices_num3", np.array([0, 100, 205]))
    dump(folder / "indices_2_num3", np.array([60, 250, 5]))
    dump(folder / "label_human", np.array([1, 0, -1]))
    p = PreferenceDataset.from_pt(folder, ds)
    assert pairs_of(p) == [(0, 0, 1, 10, 1.0), (2, 0, 5, 0, 0.0), (4, 5, 0, 5, 0.5)]
    assert set(p.source) == {"pt"}


def test_pt_dict_pickle_and_errors(tmp_path, ds):
    path = dump(tmp_path / "pt.pkl", {"indices": [0, 100], "indices_2": [60, 250], "label_human": [0.5, 1]})
    np.testing.assert_array_equal(load_pt(path, ds).mu, [0.5, 1.0])
    bad = dump(tmp_path / "pt_bad.pkl", {"indices": [0, 100], "indices_2": [60, 250], "label_human": [0, 3]})
    with pytest.raises(DataError, match=r"pt_bad\.pkl: field 'label_human': entry 1: label 3.0 is not one of 0, 1, -1.0, 0.5"):
        load_pt(bad, ds)
    keys = dump(tmp_path / "pt_keys.pkl", {"indices_1": [0], "indices_2": [60], "label_human": [0]})
    with pytest.raises(DataError, match=r"pt_keys\.pkl: field 'indices': missing"):
        load_pt(keys, ds)
    with pytest.raises(DataError, match=r"nope: file not found"):
        load_pt(tmp_path / "nope", ds)


@pytest.mark.parametrize("suffix", [".csv", ".parquet"])
def test_imported_labels_round_trip_through_save(tmp_path, ds, suffix):
    path = tmp_path / "_RLT_0.txt"
    path.write_text("0 [0, 5]\n1 [60, 110]\n2 [205, 260]\n")
    p = load_lire_rlt(path, ds)
    back = PreferenceDataset.load(p.save(tmp_path / f"prefs{suffix}"), dataset=ds)
    assert pairs_of(back) == pairs_of(p)
    assert back.source.tolist() == p.source.tolist()
