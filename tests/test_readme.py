"""The README's set-up commands stay true: CI runs exactly the README's test command."""

import pathlib
import re

ROOT = pathlib.Path(__file__).resolve().parent.parent


def _indented_commands(text: str) -> list[str]:
    return [m.group(1).strip() for m in re.finditer(r"^    (\S.*)$", text, re.M)]


def test_first_two_commands_are_serve_and_pytest():
    cmds = [c for c in _indented_commands((ROOT / "README.md").read_text()) if "venv" in c]
    assert "tissue serve" in cmds[0]
    assert "pytest" in cmds[1]


def test_ci_runs_the_readme_test_command():
    readme_test = [c for c in _indented_commands((ROOT / "README.md").read_text())
                   if "pytest" in c][0]
    ci = (ROOT / ".ci" / "run").read_text().splitlines()
    assert readme_test in [line.strip() for line in ci]
