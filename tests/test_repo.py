"""The README's set-up commands and CI must agree (the project's contract with its users)."""

import pathlib
import re

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _readme_commands() -> list[str]:
    text = (ROOT / "README.md").read_text()
    return re.findall(r"```(?:bash|sh)\n(.*?)```", text, flags=re.S)


def test_ci_runs_the_readme_test_command():
    ci_lines = [
        line.strip()
        for line in (ROOT / ".ci" / "run").read_text().splitlines()
        if line.strip() and not line.lstrip().startswith("#")
    ]
    test_command = ci_lines[-1]
    assert "pytest" in test_command
    blocks = "\n".join(_readme_commands())
    assert test_command in blocks, f"README does not contain CI's test command: {test_command!r}"


def test_package_exports_pdtd_loss():
    import driftjax

    assert callable(driftjax.pdtd_loss)
