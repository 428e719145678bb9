"""eval.seed_scheme: which start states each run seed evaluates on (sb3_pref.zoo.run_folder.eval_seeds)."""

import pytest

from sb3_pref.pipeline.config import ConfigError
from sb3_pref.utils import DataError
from sb3_pref.zoo.config import EvalConfig, RunConfig
from sb3_pref.zoo.run_folder import EVAL_SEED_OFFSET, FINAL_SEED_OFFSET, eval_seeds


def _final_states(seed: int, scheme: str, n: int = 50) -> set[int]:
    first = eval_seeds(seed, scheme)[1]
    return set(range(first, first + n))


def test_shifted_is_the_committed_arithmetic():
    for seed in (0, 1, 7):
        assert eval_seeds(seed) == eval_seeds(seed, "shifted") == (seed + EVAL_SEED_OFFSET, seed + FINAL_SEED_OFFSET)
    # the overlap the issue names: seeds 0, 1 and 2 share 48 of their 50 final start states
    assert len(_final_states(0, "shifted") & _final_states(1, "shifted") & _final_states(2, "shifted")) == 48


def test_disjoint_blocks_share_no_start_state_between_seeds():
    assert eval_seeds(0, "disjoint") == (1000, 2000) and eval_seeds(3, "disjoint") == (301000, 302000)
    seen: set[int] = set()
    for seed in range(5):
        training = set(range(eval_seeds(seed, "disjoint")[0], eval_seeds(seed, "disjoint")[0] + 1000))
        final = _final_states(seed, "disjoint", 98000)
        assert not training & final and not (training | final) & seen
        seen |= training | final


def test_bad_schemes_and_seeds_are_one_line():
    with pytest.raises(DataError, match=r"unknown seed scheme 'blocks'; expected one of \('shifted', 'disjoint'\)"):
        eval_seeds(0, "blocks")
    with pytest.raises(DataError, match=r"eval\.seed_scheme 'disjoint' needs a run seed >= 0, got -1"):
        eval_seeds(-1, "disjoint")
    with pytest.raises(ConfigError, match=r"eval\.seed_scheme"):
        EvalConfig(seed_scheme="blocks").validate()
    with pytest.raises(ConfigError, match=r"eval.final_eval_episodes must be at most 98000 with eval.seed_scheme "
                                          r"disjoint \(its episodes would reach the next block of start states\), got 98001"):
        EvalConfig(seed_scheme="disjoint", final_eval_episodes=98001).validate()
    with pytest.raises(ConfigError, match=r"eval\.eval_episodes must be at most 1000"):
        EvalConfig(seed_scheme="disjoint", eval_episodes=1001).validate()
    EvalConfig(seed_scheme="disjoint", eval_episodes=1000, final_eval_episodes=98000).validate()


def test_the_scheme_round_trips_through_the_run_config():
    config = RunConfig.from_dict("iql", "point-reach", {"eval": {"seed_scheme": "disjoint"}}, seed=2).validate()
    assert config.to_dict()["eval"]["seed_scheme"] == "disjoint"
    assert RunConfig.from_dict("iql", "point-reach", {}, seed=2).to_dict()["eval"]["seed_scheme"] == "shifted"


def test_the_lire_grid_config_resolves_with_disjoint_evaluation_and_one_pair_set():
    from sb3_pref.commands import train as train_cmd
    from sb3_pref.zoo import hyperparams

    for seed in ("0", "4"):
        args = train_cmd.build_parser().parse_args(["--algo", "iql", "--env", "box-close", "--seed", seed,
                                                    "-conf", "iql_lire_grid"])  # fmt: skip
        config, _ = hyperparams.resolve_config(args)
        resolved = config.validate().to_dict()
        assert resolved["eval"]["seed_scheme"] == "disjoint" and resolved["eval"]["final_eval_episodes"] == 50
        assert resolved["feedback"]["seed"] == 0 and resolved["feedback"]["n_feedback"] == 500
        assert resolved["reward"]["max_steps"] == 3200 and resolved["iql"]["n_timesteps"] == 50000
        # one arithmetic on every CPU kind a long grid meets (precision auto would take bf16 on AMX), fused reward steps
        assert resolved["iql"]["precision"] == resolved["reward"]["precision"] == resolved["score"]["precision"] == "fp32"
        assert resolved["reward"]["update"] == resolved["score"]["update"] == "fused"
