"""The package as pip installs it: the wheel carries every subpackage and the templates; an editable
install reads the checkout's top-level `templates/`."""
from __future__ import annotations

import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from diffplan.problem.writer import render_init
from diffplan.resources import template_loader, templates

ROOT = Path(__file__).resolve().parent.parent
TEMPLATES = sorted(p.name for p in (ROOT / "templates").iterdir())


def _run(args: list[str], *, cwd: Path, env: dict | None = None) -> str:
    out = subprocess.run(args, cwd=cwd, env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stdout + out.stderr
    return out.stdout


def _pip_install(wheel: Path, target: Path) -> Path:
    """`pip install` the wheel into target (offline, no dependencies: they are this interpreter's)."""
    _run([sys.executable, "-m", "pip", "install", "--no-deps", "--no-index", "--no-cache-dir", "-q",
          "--target", str(target), str(wheel)], cwd=target.parent)
    return target


def _env(**extra: str) -> dict:
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}  # not the checkout
    return {**env, "NO_COLOR": "1", **extra}


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--no-cache-dir", "-q",
          "-w", str(out), str(ROOT)], cwd=out)
    (whl,) = out.glob("diffplan-*.whl")
    return whl


def test_the_checkout_has_no_symlinks_and_no_package_templates():
    for top in ("diffplan", "templates", "problems", "tests", "docs", "benchmarks"):
        assert not [p for p in (ROOT / top).rglob("*") if p.is_symlink()], top
    assert not (ROOT / "diffplan" / "templates").exists()
    assert {"problem.yaml.j2", "report.html.j2", "report.md.j2"} <= set(TEMPLATES)


def test_the_wheel_lists_every_subpackage_and_template(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    subpackages = sorted(p.parent.relative_to(ROOT).as_posix() for p in (ROOT / "diffplan").rglob("__init__.py"))
    assert {"diffplan", "diffplan/problem", "diffplan/stages/train", "diffplan/stages/report"} <= set(subpackages)
    for pkg in subpackages:
        for module in (ROOT / pkg).glob("*.py"):
            assert f"{pkg}/{module.name}" in names
    for name in TEMPLATES:
        assert zipfile.ZipFile(wheel).read(f"diffplan/templates/{name}") == (ROOT / "templates" / name).read_bytes()
    assert "diffplan/py.typed" in names
    assert not [n for n in names if "__pycache__" in n or n.startswith(("templates/", "tests/"))]
    entry_points = zipfile.ZipFile(wheel).read("diffplan-0.1.0.dist-info/entry_points.txt").decode()
    assert "diffplan = diffplan.cli:main" in entry_points


def test_an_installed_wheel_reads_its_own_templates(wheel, tmp_path):
    target = _pip_install(wheel, tmp_path / "site")
    env = _env(PYTHONPATH=str(target))
    work = tmp_path / "work"
    work.mkdir()
    # the console script pip wrote: `init` renders the packaged problem.yaml.j2
    _run([str(target / "bin" / "diffplan"), "init", "robot"], cwd=work, env=env)
    assert (work / "robot.yaml").read_text() == render_init("robot")
    code = ("import diffplan, jinja2\nfrom diffplan.resources import template_loader, templates\n"
            "print(diffplan.__file__)\nprint(templates())\nenv = jinja2.Environment()\n"
            "for name in ('report.html.j2', 'report.md.j2'):\n"
            "    print(template_loader().get_source(env, name)[1])\n")
    module, folder, *report = _run([sys.executable, "-c", code], cwd=work, env=env).splitlines()
    assert Path(module) == target / "diffplan" / "__init__.py"
    assert Path(folder) == target / "diffplan" / "templates"
    assert [Path(p) for p in report] == [target / "diffplan" / "templates" / n for n in ("report.html.j2", "report.md.j2")]


def test_the_checkout_reads_the_top_level_templates():
    import jinja2

    assert Path(str(templates())) == ROOT / "templates"
    source, filename, _ = template_loader().get_source(jinja2.Environment(), "report.md.j2")
    assert Path(filename) == ROOT / "templates" / "report.md.j2"
    assert source == (ROOT / "templates" / "report.md.j2").read_text()
    with pytest.raises(jinja2.TemplateNotFound):
        template_loader().get_source(jinja2.Environment(), "missing.j2")


def test_an_editable_install_reads_the_checkout_templates(tmp_path):
    # the PEP 660 hook `pip install -e .` calls, then pip installs its wheel into a site folder
    built = tmp_path / "built"
    built.mkdir()
    code = f"from hatchling.build import build_editable\nprint(build_editable({str(built)!r}))"
    name = _run([sys.executable, "-c", code], cwd=ROOT, env=_env()).strip().splitlines()[-1]
    target = _pip_install(built / name, tmp_path / "site")
    code = (f"import site\nsite.addsitedir({str(target)!r})\n"
            "import diffplan\nfrom diffplan.resources import templates\nprint(diffplan.__file__)\nprint(templates())")
    module, folder = _run([sys.executable, "-c", code], cwd=tmp_path, env=_env()).splitlines()
    assert Path(module) == ROOT / "diffplan" / "__init__.py"
    assert Path(folder) == ROOT / "templates"  # edits to templates/ show without a reinstall
