"""The documentation matches the code: every stage option is documented, the README's commands exist."""
from __future__ import annotations

import re
from dataclasses import fields
from pathlib import Path

from diffplan.expr import FUNCTIONS
from diffplan.options import STAGE_OPTIONS

ROOT = Path(__file__).resolve().parent.parent


def test_every_stage_option_is_documented():
    doc = (ROOT / "docs" / "problem-format.md").read_text()
    for section, cls in STAGE_OPTIONS.items():
        part = doc.split(f"### `{section}`", 1)
        assert len(part) == 2, f"docs/problem-format.md has no section for `{section}`"
        body = part[1].split("###", 1)[0]
        for f in fields(cls):
            assert f"| `{f.name}` |" in body, f"`{section}.{f.name}` is not documented"


def test_every_expression_function_is_documented():
    doc = (ROOT / "docs" / "problem-format.md").read_text()
    for name in FUNCTIONS:
        assert f"`{name}`" in doc, name


def test_ci_runs_the_readme_test_command():
    readme = (ROOT / "README.md").read_text()
    m = re.search(r"<!-- test-command -->\n```bash\n(.+)\n```", readme)
    assert m and "pytest" in m.group(1)
    assert "<!-- test-command -->" in (ROOT / ".ci" / "run").read_text()
