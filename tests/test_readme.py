"""The README's set-up commands are the ones CI runs."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _readme_commands() -> dict[str, str]:
    text = (ROOT / "README.md").read_text()
    found = {}
    for key in ("install", "test"):
        m = re.search(rf"<!-- {key} -->\s*```(?:bash|sh)?\n(.+?)\n```", text, re.S)
        assert m, f"README.md has no fenced block after <!-- {key} -->"
        found[key] = m.group(1).strip()
    return found


def test_ci_runs_the_readme_commands():
    ci = (ROOT / ".ci" / "run").read_text().splitlines()
    for key, command in _readme_commands().items():
        assert command in ci, f"the README's {key} command {command!r} is not a line of .ci/run"


def test_cli_without_subcommand_prints_help(capsys):
    from sb3_pref.commands.main import main

    assert main([]) == 2
    assert "collect" in capsys.readouterr().out


def test_readme_point_example_runs_and_learns(capsys, one_thread):
    """The README's stage-by-stage example works as written, and its policy beats the untrained policy (same
    constructor, same seed, same evaluation episodes) on the printed success rate and on the ground-truth return.

    Measured (one thread, fp32): success 0.00 untrained -> 1.00 trained over the 20 episodes; ground-truth return
    -36.8 -> 27.8."""
    import re

    import sb3_pref
    from sb3_pref import IQL

    text = (ROOT / "README.md").read_text()
    blocks = re.findall(r"```python\n(.+?)```", text, re.S)
    example = next(b for b in blocks if "make_point_dataset" in b)
    namespace: dict = {}
    exec(compile(example, "README.md", "exec"), namespace)
    n_aug, success = capsys.readouterr().out.split()[-2:]
    assert int(n_aug) > 1000
    # The baseline: the example's IQL before learn(), evaluated the way the example evaluates its model.
    env, model = namespace["env"], namespace["model"]
    untrained = IQL("MlpPolicy", env, n_steps=2000, seed=0)
    before = sb3_pref.evaluate(untrained, env, n_episodes=20, seed=0)
    assert float(success) >= before["success_rate"] + 0.5, (before["success_rate"], success)
    assert float(success) == sb3_pref.evaluate(model, env, n_episodes=20, seed=0)["success_rate"]
    # On the task's own reward too (the example's env reports the learned reward)
    gt_env = sb3_pref.make_env("point-reach", seed=0, terminate_on_success=False)
    gt_before = sb3_pref.evaluate(untrained, gt_env, n_episodes=20, seed=0)["mean_return"]
    gt_after = sb3_pref.evaluate(model, gt_env, n_episodes=20, seed=0)["mean_return"]
    assert gt_after > gt_before + 30.0, (gt_before, gt_after)
