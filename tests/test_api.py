"""The public API: `diffplan/__init__.py` re-exports lazily, and every public name documents itself."""
from __future__ import annotations

import ast
import inspect
import subprocess
import sys
from pathlib import Path

import pytest
import torch

import diffplan

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = ROOT / "diffplan"


def test_import_diffplan_loads_no_torch_and_every_export_resolves():
    code = ("import sys, diffplan\n"
            "assert 'torch' not in sys.modules, 'import diffplan pulled in torch'\n"
            "missing = [n for n in diffplan.__all__ if not hasattr(diffplan, n)]\n"
            "assert not missing, missing\n")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=ROOT)


def test_status_and_check_load_no_torch(tmp_path):
    """Commands that compute nothing heavy skip torch's import (about 2.5 s of each call): status
    computes the keys, check the controllability verdict (numpy, scipy and sympy)."""
    problem = str(ROOT / "tests" / "problems" / "integrator2d.yaml")
    code = ("import sys\n"
            "from diffplan.cli import main\n"
            "sys.argv = ['diffplan', *sys.argv[1:]]\n"
            "try:\n    main()\nexcept SystemExit as e:\n    assert not e.code, e.code\n"
            "assert 'torch' not in sys.modules, 'the command pulled in torch'\n")
    for args in (["status", problem], ["check", problem], ["check", problem, "--json"]):
        out = subprocess.run([sys.executable, "-c", code, *args], cwd=tmp_path, capture_output=True, text=True)
        assert out.returncode == 0, (args, out.stderr[-2000:])
    # a stage that computes does import it (the check above is not vacuous)
    forward = subprocess.run([sys.executable, "-c", code, "forward", problem, "--set", "forward.particles=50"],
                             cwd=tmp_path, capture_output=True, text=True)
    assert "the command pulled in torch" in forward.stderr


def test_unknown_attribute_is_an_attribute_error():
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        diffplan.nope  # noqa: B018


def test_exports_are_the_objects_of_their_modules():
    from diffplan.pipeline.runner import Pipeline
    from diffplan.problem.loader import load_problem

    assert diffplan.Pipeline is Pipeline and diffplan.load_problem is load_problem
    assert set(diffplan.__all__) <= set(dir(diffplan))


@pytest.mark.parametrize("name", [n for n in diffplan.__all__ if n != "__version__"])
def test_public_functions_have_args_returns_and_type_hints(name):
    obj = getattr(diffplan, name)
    if not callable(obj) or isinstance(obj, dict):
        return  # a registry: documented where it is defined
    doc = inspect.getdoc(obj) or ""
    assert doc and doc != inspect.getdoc(object), f"{name} has no docstring"
    if inspect.isfunction(obj):
        assert "Args:" in doc and "Returns:" in doc, f"{name}: the docstring needs Args: and Returns:"
        sig = inspect.signature(obj)
        unhinted = [p for p in sig.parameters if sig.parameters[p].annotation is inspect.Parameter.empty
                    and p not in ("f", "x0", "geometry")]  # duck-typed: a callable, a tensor, any reflector
        assert not unhinted, f"{name}: parameters without a type hint: {unhinted}"
        assert sig.return_annotation is not inspect.Signature.empty, f"{name}: no return type hint"
        for p in sig.parameters:
            assert p in doc, f"{name}: parameter {p!r} is not described under Args:"


def _modules():
    return sorted(p for p in PACKAGE.rglob("*.py") if p.name != "__main__.py")


def _module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


@pytest.mark.parametrize("path", _modules(), ids=lambda p: str(p.relative_to(ROOT)))
def test_every_module_declares_all_and_it_is_its_public_surface(path):
    import importlib

    mod = importlib.import_module(_module_name(path))
    assert "__all__" in vars(mod), f"{path.relative_to(ROOT)} has no __all__"
    missing = [n for n in mod.__all__ if not hasattr(mod, n)]
    assert not missing, f"{path.relative_to(ROOT)}: __all__ names what the module does not have: {missing}"
    if path.name == "__init__.py":
        return  # a package's surface is what it re-exports
    public = [node.name for node in ast.parse(path.read_text()).body
              if isinstance(node, (ast.FunctionDef, ast.ClassDef)) and not node.name.startswith("_")]
    undeclared = [n for n in public if n not in mod.__all__]
    assert not undeclared, (f"{path.relative_to(ROOT)}: public functions/classes missing from __all__ "
                            f"(add them, or make them private with a leading _): {undeclared}")


def _readme_block(marker: str) -> str:
    text = (ROOT / "README.md").read_text()
    after = text.split(f"<!-- {marker} -->", 1)[1]
    return after.split("```python\n", 1)[1].split("```", 1)[0]


def test_the_readme_python_example_runs_through_the_public_api(tmp_path, monkeypatch, capsys):
    # the README's block, as written, from a fresh folder: every call it makes is public
    import diffplan

    code = _readme_block("api-example").replace('"problems/unicycle.yaml"', repr(str(ROOT / "problems" / "unicycle.yaml")))
    monkeypatch.chdir(tmp_path)
    exec(compile(code, "README.md", "exec"), {"__name__": "readme"})
    lines = capsys.readouterr().out.strip().splitlines()
    assert "controllable" in lines[0]
    ratio = float(lines[1])
    assert 0 < ratio < 0.11  # 0.053 measured (2026-12-22): within 2x of what the small law reaches
    report = Path(lines[2])
    assert report.is_file() and report.suffix == ".html" and tmp_path in report.parents
    # the same pipeline, by its other names: the artifacts the block made are reused
    problem = diffplan.load_problem(ROOT / "problems" / "unicycle.yaml", overrides=[
        "forward.particles=1000", "forward.snapshots=20", "train.extra_queries=500", "train.epochs=100",
        "train.batch_size=2048", "train.lr=3e-3", "rollout.particles=500"])
    pipe = diffplan.Pipeline(problem, cache=diffplan.Cache(tmp_path / ".diffplan"))
    assert pipe.rollout()["energy_ratio"] == ratio
    assert pipe.forward().particles.shape[1:] == (1000, problem.d)
    u = diffplan.controller(problem, cache=diffplan.Cache(tmp_path / ".diffplan"))(1.0, torch.zeros(3, problem.d))
    assert u.shape == (3, problem.m) and torch.isfinite(u).all()
    assert pipe.ran == []  # nothing recomputed
