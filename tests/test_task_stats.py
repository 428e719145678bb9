"""Task-level statistics (sb3_pref.zoo.task_stats): the hierarchical bootstrap and the Wilcoxon test over task means."""

from __future__ import annotations

import numpy as np
import pytest

from sb3_pref.zoo import stats, task_stats


def _scores(diffs_by_task, n_seeds=3, base=0.4):
    out = {}
    for i, d in enumerate(diffs_by_task):
        env = f"task-{i}"
        out[(env, "mr-linear")] = {s: base + 0.01 * s for s in range(n_seeds)}
        out[(env, "cuda")] = {s: base + 0.01 * s + d for s in range(n_seeds)}
    return out


def test_wilcoxon_of_eight_positive_task_means_is_the_exact_smallest_p():
    result = task_stats.compute_task_level(_scores([0.1, 0.2, 0.3, 0.05, 0.15, 0.25, 0.35, 0.12]),
                                           [f"task-{i}" for i in range(8)], "cuda", "mr-linear", reps=200)
    w = result["wilcoxon"]
    assert (w["n_tasks"], w["up"], w["down"]) == (8, 8, 0)
    assert w["p_value"] == pytest.approx(2 / 2**8)
    # a constant positive per-seed difference on every task: the paired interval is one point
    d = result["mean_difference"]
    assert d["value"] == pytest.approx(np.mean([0.1, 0.2, 0.3, 0.05, 0.15, 0.25, 0.35, 0.12]))
    assert d["ci"][0] > 0.05 and d["ci"][1] < 0.35
    assert result["probability_of_improvement"]["value"] > 0.5


def test_equal_task_means_are_dropped_and_all_equal_gives_no_test():
    env = [f"task-{i}" for i in range(4)]
    result = task_stats.compute_task_level(_scores([0.0, 0.0, 0.0, 0.0], n_seeds=2), env, "cuda", "mr-linear", reps=50)
    assert result["wilcoxon"]["p_value"] is None
    assert result["wilcoxon"]["note"] == "every task mean is equal: no test"
    assert result["mean_difference"]["ci"] == [0.0, 0.0]
    mixed = task_stats.compute_task_level(_scores([0.0, 0.2, -0.1, 0.3]), env, "cuda", "mr-linear", reps=50)
    assert mixed["wilcoxon"]["n_nonzero"] == 3 and mixed["wilcoxon"]["up"] == 2


def test_hierarchical_interval_covers_task_spread_that_the_stratified_one_does_not_see():
    rng = np.random.RandomState(1)
    diffs = [0.4, -0.3, 0.5, -0.2, 0.45, -0.25, 0.0, 0.1]  # tasks disagree strongly; seeds agree within a task
    envs = [f"task-{i}" for i in range(8)]
    scores = {}
    for i, d in enumerate(diffs):
        base = rng.uniform(0.2, 0.5, size=5)
        scores[(envs[i], "mr-linear")] = dict(enumerate(base))
        scores[(envs[i], "cuda")] = dict(enumerate(base + d + rng.normal(0, 0.01, size=5)))
    hier = task_stats.compute_task_level(scores, envs, "cuda", "mr-linear", reps=500)["probability_of_improvement"]
    x = np.array([[scores[(e, "cuda")][s] for e in envs] for s in range(5)])
    y = np.array([[scores[(e, "mr-linear")][s] for e in envs] for s in range(5)])
    point, strat = stats.stratified_bootstrap(lambda a, b: np.array([stats.probability_of_improvement(a, b)]),
                                              (x, y), 500)
    assert hier["value"] == pytest.approx(point[0])
    assert (hier["ci"][1] - hier["ci"][0]) > 3 * (strat[1, 0] - strat[0, 0])


def test_deterministic_and_missing_tasks_are_listed():
    scores = _scores([0.1, -0.05, 0.2, 0.3])
    del scores[("task-3", "cuda")]
    envs = ["task-0", "task-1", "task-2", "task-3"]
    a = task_stats.compute_task_level(scores, envs, "cuda", "mr-linear", reps=100, seed=3)
    b = task_stats.compute_task_level(scores, envs, "cuda", "mr-linear", reps=100, seed=3)
    assert a == b
    assert a["envs"] == ["task-0", "task-1", "task-2"] and a["left_out"] == ["task-3"]
    text = task_stats.to_markdown(a)
    assert "left out (no run of both): task-3" in text and "Wilcoxon signed-rank over 3 task means" in text


def test_fewer_than_three_tasks_get_no_task_level_comparison():
    result = task_stats.compute_task_level(_scores([0.3]), ["task-0"], "cuda", "mr-linear", reps=20)
    assert "mean_difference" not in result and "wilcoxon" not in result
    assert result["note"] == "1 task(s) with runs of both: a comparison with tasks as the unit needs at least 3"
    assert task_stats.to_markdown(result).splitlines()[-1] == (
        "1 task(s) with runs of both: a comparison with tasks as the unit needs at least 3.")


def test_paired_bootstrap_needs_equal_seed_counts():
    with pytest.raises(ValueError, match=r"^a paired bootstrap needs the same seeds for every method of a task$"):
        task_stats.hierarchical_bootstrap(lambda t: 0.0, [(np.zeros(3), np.zeros(2))], reps=5, paired=True)
    with pytest.raises(ValueError, match=r"^no task to resample$"):
        task_stats.hierarchical_bootstrap(lambda t: 0.0, [], reps=5)
