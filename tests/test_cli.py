"""The command line as a user meets it: exit codes, stdout/stderr, the cache through the CLI."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
UNICYCLE = ROOT / "problems" / "unicycle.yaml"


def diffplan(*args: str, cwd: Path, env: dict | None = None) -> subprocess.CompletedProcess:
    full_env = {**os.environ, "NO_COLOR": "1", "COLUMNS": "200", **(env or {})}
    full_env.pop("DIFFPLAN_CACHE_DIR", None)
    return subprocess.run([sys.executable, "-m", "diffplan", *args], cwd=cwd, env=full_env,
                          capture_output=True, text=True, timeout=600)


def test_help_is_fast_and_imports_no_torch():
    code = ("import sys\nimport diffplan.cli as c\nsys.argv = ['diffplan', '--help']\n"
            "try:\n    c.main()\nexcept SystemExit:\n    pass\n"
            "print('TORCH' if 'torch' in sys.modules else 'NO-TORCH', file=sys.stderr)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert "NO-TORCH" in out.stderr
    assert "check" in out.stdout and "rollout" in out.stdout


@pytest.mark.parametrize("command", ["check", "train", "run", "export", "status"])
def test_a_mistake_in_the_file_is_reported_before_torch_is_imported(tmp_path, command):
    """The file and the --set values are validated first: a typo costs a second, not torch's import."""
    bad = tmp_path / "bad.yaml"
    bad.write_text(UNICYCLE.read_text().replace("horizon:", "horizon: -1\nold_horizon:", 1))
    code = ("import sys\nimport diffplan.cli as c\n"
            f"sys.argv = ['diffplan', {command!r}, {str(bad)!r}, '--cache-dir', {str(tmp_path / 'c')!r}]\n"
            "try:\n    c.main()\nexcept SystemExit as e:\n    print('EXIT', e.code, file=sys.stderr)\n"
            "print('TORCH' if 'torch' in sys.modules else 'NO-TORCH', file=sys.stderr)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert "EXIT 2" in out.stderr and "bad.yaml:" in out.stderr and "horizon" in out.stderr, out.stderr
    assert "NO-TORCH" in out.stderr
    assert not (tmp_path / "c").exists()


def test_version_prints_the_packages_version_on_stdout_without_torch():
    from diffplan import __version__

    code = ("import sys\nimport diffplan.cli as c\nsys.argv = ['diffplan', '--version']\n"
            "try:\n    c.main()\nexcept SystemExit as e:\n    print('EXIT', e.code, file=sys.stderr)\n"
            "print('TORCH' if 'torch' in sys.modules else 'NO-TORCH', file=sys.stderr)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.stdout.strip() == f"diffplan {__version__}"
    assert "EXIT 0" in out.stderr and "NO-TORCH" in out.stderr


def test_every_command_has_help(tmp_path):
    for cmd in ("check", "forward", "train", "rollout", "report", "run", "export", "robustness", "status",
                "clean", "init"):
        out = diffplan(cmd, "--help", cwd=tmp_path)
        assert out.returncode == 0, out.stderr
        assert "Example:" in out.stdout


def test_invalid_problem_exits_2_without_traceback(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text(UNICYCLE.read_text().replace("horizon:", "horizon: -1\nold_horizon:", 1))
    out = diffplan("check", str(bad), cwd=tmp_path)
    assert out.returncode == 2
    assert "Traceback" not in out.stderr
    assert f"{bad}:" in out.stderr or "bad.yaml:" in out.stderr
    missing = diffplan("forward", str(tmp_path / "nope.yaml"), cwd=tmp_path)
    assert missing.returncode == 2 and "Traceback" not in missing.stderr and "nope.yaml" in missing.stderr


def test_bad_override_exits_2(tmp_path):
    out = diffplan("status", str(UNICYCLE), "--set", "train.epochz=3", cwd=tmp_path)
    assert out.returncode == 2
    assert "train.epochz" in out.stderr and "epochs" in out.stderr  # did you mean
    assert "Traceback" not in out.stderr


def test_a_cached_check_of_another_file_shows_this_files_name(tmp_path):
    """Two files with the same system share the check's artifact (the name is not in its key);
    the second file's check is titled with its own name, not the first's."""
    other = tmp_path / "other.yaml"
    other.write_text("name: my-robot\n" + UNICYCLE.read_text())
    assert diffplan("check", str(UNICYCLE), cwd=tmp_path).returncode == 0
    out = diffplan("check", str(other), cwd=tmp_path)
    assert out.returncode == 0 and "check cached" in out.stderr
    assert "check: my-robot" in out.stdout and "check: unicycle" not in out.stdout


def test_check_json_status_and_staleness(tmp_path):
    out = diffplan("check", str(UNICYCLE), "--json", cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    json.loads(out.stdout)  # stdout is exactly one JSON document
    rows = {r["stage"]: r for r in json.loads(diffplan("status", str(UNICYCLE), "--json", cwd=tmp_path).stdout)}
    assert rows["check"]["state"] == "cached"
    assert rows["forward"]["state"] == "missing"
    # a horizon edit makes check stale and says why
    rows = {r["stage"]: r for r in json.loads(
        diffplan("status", str(UNICYCLE), "--json", "--set", "horizon=7", cwd=tmp_path).stdout)}
    assert rows["check"]["state"] == "stale"
    assert "`horizon` changed" in rows["check"]["reasons"]
    # a description edit invalidates nothing
    edited = tmp_path / "unicycle.yaml"
    text = UNICYCLE.read_text()
    edited.write_text(text.replace("description:", "description: EDITED.", 1) if "description:" in text
                      else "description: EDITED\n" + text)
    assert edited.read_text() != text
    rows_same = json.loads(diffplan("status", str(UNICYCLE), "--json", cwd=tmp_path).stdout)
    rows_edit = json.loads(diffplan("status", str(edited), "--json", cwd=tmp_path).stdout)
    assert [r["key"] for r in rows_same] == [r["key"] for r in rows_edit]


def test_clean_removes_entries(tmp_path):
    assert diffplan("check", str(UNICYCLE), "--json", cwd=tmp_path).returncode == 0
    out = diffplan("clean", str(UNICYCLE), cwd=tmp_path)
    assert out.returncode == 0 and "removed 1 entry" in out.stderr
    rows = {r["stage"]: r for r in json.loads(diffplan("status", str(UNICYCLE), "--json", cwd=tmp_path).stdout)}
    assert rows["check"]["state"] == "missing"


def test_init_writes_a_valid_problem(tmp_path):
    out = diffplan("init", "robot", cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    path = tmp_path / "robot.yaml"
    assert path.read_text().lstrip().startswith("#")  # commented
    assert diffplan("status", str(path), cwd=tmp_path).returncode == 0
    like = diffplan("init", "uni2", "--like", str(UNICYCLE), cwd=tmp_path)
    assert like.returncode == 0, like.stderr
    assert "cos(theta)" in (tmp_path / "uni2.yaml").read_text()
    again = diffplan("init", "robot", cwd=tmp_path)
    assert again.returncode == 2 and "exists" in again.stderr


def test_report_without_a_run_says_what_to_do(tmp_path):
    out = diffplan("report", cwd=tmp_path)
    assert out.returncode == 2
    assert "diffplan run" in out.stderr and "Traceback" not in out.stderr


@pytest.mark.parametrize("device", ["gpu"])
def test_bad_device(tmp_path, device):
    out = diffplan("forward", str(UNICYCLE), "--device", device, cwd=tmp_path)
    assert out.returncode == 2 and "--device" in out.stderr
