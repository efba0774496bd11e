"""The documentation matches the code: every stage option is documented, the README's commands exist."""
from __future__ import annotations

import re
from dataclasses import fields
from pathlib import Path

import pytest

from diffplan.problem.expr import FUNCTIONS
from diffplan.problem.options import STAGE_OPTIONS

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


def _run_all():
    """benchmarks/run_all.py, imported."""
    import sys

    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        import run_all
    finally:
        sys.path.pop(0)
    return run_all


def test_results_tables_are_the_committed_results_file():
    """Every results table in the README and docs/results.md is `run_all.py --render` of the results
    file it names, which is committed: every figure traces back to one run's machine, versions and
    commit."""
    import json

    run_all = _run_all()
    docs = []
    for page in ("README.md", "docs/results.md"):
        text = (ROOT / page).read_text()
        blocks = re.findall(r"<!-- results-table: ([^>]+?) -->\n(.*?)\n<!-- /results-table -->", text, re.S)
        assert blocks, f"{page} has no <!-- results-table: FILE --> block"
        for names, table in blocks:
            paths = [ROOT / name for name in names.split()]
            for path in paths:
                assert path.is_file() and path.parent == ROOT / "benchmarks" / "results", (page, path)
                doc = json.loads(path.read_text())
                assert doc["git"]["commit"] and doc["machine"]["cpus"] and doc["machine"]["versions"]["torch"]
            assert table.strip() == run_all.render_files(paths).strip(), page
            docs.append(json.loads(paths[-1].read_text()))
    # the renderer does show the figures of the file (a changed figure changes the table)
    for doc in docs:  # each table's kind (results, untuned, start) has its own columns
        changed = json.loads(json.dumps(doc))
        for name, v in doc["runs"][0]["metrics"].items():
            if isinstance(v, float):
                changed["runs"][0]["metrics"][name] = 12.5 * v + 1.0
                if "over_seeds" in changed["runs"][0] and name in changed["runs"][0]["over_seeds"]:
                    changed["runs"][0]["over_seeds"][name]["mean"] = 12.5 * v + 1.0  # a run over seeds: their mean
        assert run_all.render_table(changed) != run_all.render_table(doc), doc.get("suite")


def test_a_later_results_file_replaces_the_rows_of_its_labels():
    run_all = _run_all()

    def run(label, ratio):
        return {"label": label, "metrics": {"energy_ratio": ratio}, "wall_s": {}, "total_s": 1.0}

    first = {"suite": "shipped", "git": {"commit": "a"}, "runs": [run("one", 0.5), run("two", 0.25)]}
    later = {"suite": "shipped", "git": {"commit": "b"}, "runs": [run("two", 0.125), run("three", 0.0625)]}
    merged = run_all.merge_results([first, later])
    assert [(r["label"], r["metrics"]["energy_ratio"]) for r in merged["runs"]] == [
        ("one", 0.5), ("two", 0.125), ("three", 0.0625)]
    assert merged["git"]["commit"] == "a" and [r["label"] for r in first["runs"]] == ["one", "two"]
    with pytest.raises(ValueError, match="suite 'untuned'"):
        run_all.merge_results([first, {**later, "suite": "untuned"}])


def test_the_readme_example_problem_loads_and_its_stages_fit_the_defaults():
    from diffplan.problem.loader import load_problem_text
    from diffplan.stages.forward.stage import snapshot_steps

    readme = (ROOT / "README.md").read_text()
    m = re.search(r"<!-- example-problem -->\n```yaml\n(.*?)```", readme, re.S)
    assert m
    example = load_problem_text(m.group(1), file="README.md")
    assert example.states == ("x", "y") and example.train.algorithm == "kde"
    snapshot_steps(example)  # the default snapshots fit its horizon / dt (else a StageError)


DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def test_every_python_file_the_docs_name_exists():
    """`a/b.py` in the docs is a path under diffplan/ or the repository: renamed modules break no link."""
    missing = []
    for doc in DOCS:
        for ref in re.findall(r"`([A-Za-z_][\w/]*\.py)`", doc.read_text()):
            if not ((ROOT / "diffplan" / ref).exists() or (ROOT / ref).exists()):
                missing.append(f"{doc.relative_to(ROOT)}: `{ref}`")
    assert not missing, "the docs name files that do not exist:\n" + "\n".join(missing)


def test_the_architecture_doc_lists_every_module():
    text = (ROOT / "docs" / "architecture.md").read_text()
    tree = text.split("```", 2)[1]  # the package tree, the doc's first code block
    missing = []
    for path in sorted((ROOT / "diffplan").rglob("*.py")):
        rel = path.relative_to(ROOT / "diffplan")
        if rel.name in ("__init__.py", "__main__.py") and rel.parent != Path("."):
            continue  # a package is listed by its folder
        if rel.name.startswith("_") and rel.name != "__init__.py":
            continue  # private helpers
        for part in rel.parent.parts:
            if f"{part}/" not in tree:
                missing.append(f"{part}/")
        if rel.name not in tree:
            missing.append(str(rel))
    assert not missing, "docs/architecture.md's tree lacks: " + ", ".join(sorted(set(missing)))


def test_the_docs_hold_no_control_characters():
    """A formula written through an escaping string loses its backslashes to control characters
    ("\\frac" -> form feed + "rac", "\\tau" -> tab + "au"): none may reach a committed text file."""
    texts = [ROOT / "README.md", ROOT / "CHANGELOG.md", *sorted((ROOT / "docs").glob("*.md")),
             *sorted((ROOT / "problems").glob("*.yaml")), *sorted((ROOT / "examples").glob("*.yaml"))]
    bad = re.compile(r"[\x00-\x09\x0b-\x1f\x7f]")  # a tab too: "\tau" -> tab + "au"
    found = [f"{p.relative_to(ROOT)}:{i}" for p in texts
             for i, line in enumerate(p.read_text(encoding="utf-8").splitlines(), 1) if bad.search(line)]
    assert not found, f"control characters in {found}"
