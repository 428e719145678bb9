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
    from sb3_pref.cli import main

    assert main([]) == 2
    assert "collect" in capsys.readouterr().out


def test_readme_point_example_runs_and_learns(capsys, one_thread):
    """The README's stage-by-stage example works as written, and its policy reaches the goal."""
    import re

    text = (ROOT / "README.md").read_text()
    blocks = re.findall(r"```python\n(.+?)```", text, re.S)
    example = next(b for b in blocks if "make_point_dataset" in b)
    namespace: dict = {}
    exec(compile(example, "README.md", "exec"), namespace)
    n_aug, success = capsys.readouterr().out.split()[-2:]
    assert int(n_aug) > 1000
    assert float(success) >= 0.5
