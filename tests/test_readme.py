"""The README's commands are the ones CI and newcomers run, and docs/configuration.md
names every setting: keep them in step."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def readme_commands() -> list[str]:
    text = (ROOT / "README.md").read_text()
    return re.findall(r"^    (python3 -m venv .*)$", text, flags=re.M)


def test_ci_runs_the_readme_test_command():
    commands = readme_commands()
    assert len(commands) >= 2, "the README opens with the service and the test command"
    test_command = next(c for c in commands if c.endswith("pytest"))
    assert test_command in (ROOT / ".ci" / "run").read_text()


def test_torch_is_pinned_to_the_cpu_wheel():
    assert '"torch==2.13.0"' in (ROOT / "pyproject.toml").read_text()


def test_the_configuration_page_lists_every_setting():
    from pydantic import BaseModel

    from efiln.service.settings import Settings

    def variables():  # a nested model's fields are set as EFILN_<FIELD>__<SUBFIELD>
        for name, info in Settings.model_fields.items():
            kind = info.annotation
            if isinstance(kind, type) and issubclass(kind, BaseModel):
                yield from (f"EFILN_{name.upper()}__{sub.upper()}" for sub in kind.model_fields)
            else:
                yield f"EFILN_{name.upper()}"

    text = (ROOT / "docs" / "configuration.md").read_text()
    missing = [name for name in variables() if f"| `{name}` |" not in text]
    assert not missing, f"settings missing from docs/configuration.md's tables: {missing}"
