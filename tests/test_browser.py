"""The HTML report in a real browser: headless Chromium (Debian's `chromium` and `chromium-driver`)
driven by selenium. Every image and the animation must load (natural sizes > 0), the page must
log no console error, and a screenshot is kept as an artifact (`DIFFPLAN_TEST_ARTIFACTS`, default
./test-artifacts). `.ci/run` installs the browser when it is missing and sets DIFFPLAN_CI, under
which a missing browser fails this test instead of skipping it.
"""
from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest
from conftest import ROOT, TEST_PROBLEMS

from diffplan.pipeline.cache import Cache
from diffplan.pipeline.runner import Pipeline
from diffplan.problem.loader import load_problem

pytestmark = pytest.mark.usefixtures("one_thread")

CHROMIUM, DRIVER = shutil.which("chromium"), shutil.which("chromedriver")
# the flags this closed network needs: no background connections, no first-run, no sandbox as root
FLAGS = ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage", "--disable-quic",
         "--no-first-run", "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--window-size=1200,1600")


def _browser(tmp_path: Path):
    missing = [name for name, path in (("chromium", CHROMIUM), ("chromedriver", DRIVER)) if path is None]
    try:
        from selenium import webdriver
        from selenium.webdriver.chrome.service import Service
    except ImportError:
        missing.append("selenium (pip install -e '.[test]')")
    if missing:
        why = f"no {', '.join(missing)} (Debian: apt-get install chromium chromium-driver)"
        if os.environ.get("DIFFPLAN_CI"):
            pytest.fail(f"CI must test the report in a browser, but there is {why}")
        pytest.skip(why)
    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for flag in (*FLAGS, f"--user-data-dir={tmp_path / 'profile'}"):
        opts.add_argument(flag)
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    return webdriver.Chrome(service=Service(DRIVER), options=opts)


def test_the_report_loads_every_image_and_the_animation_in_chromium_with_no_console_error(tmp_path):
    problem = load_problem(TEST_PROBLEMS / "integrator2d.yaml", ["rollout.frames=12"])
    page = Pipeline(problem, cache=Cache(tmp_path / "cache")).report()
    driver = _browser(tmp_path)
    try:
        driver.get(page.as_uri())
        driver.set_script_timeout(30)
        images = driver.execute_async_script("""
            const done = arguments[arguments.length - 1];
            const imgs = Array.from(document.images);
            Promise.all(imgs.map(i => i.complete ? null : new Promise(r => { i.onload = r; i.onerror = r; })))
              .then(() => done(imgs.map(i => [i.getAttribute('src'), i.naturalWidth, i.naturalHeight])));
        """)
        logs = driver.get_log("browser")
        out = Path(os.environ.get("DIFFPLAN_TEST_ARTIFACTS", ROOT / "test-artifacts"))
        out.mkdir(parents=True, exist_ok=True)
        shot = out / "report-chromium.png"
        assert driver.save_screenshot(str(shot))
    finally:
        driver.quit()
    figures = sorted(p.name for p in page.parent.glob("*.png"))
    assert images and images[0][0] == "swarm.gif"  # the animation first, at the top
    assert sorted(src for src, *_ in images[1:]) == figures  # every figure is on the page
    assert all(w > 0 and h > 0 for _, w, h in images), [src for src, w, h in images if not (w > 0 and h > 0)]
    assert not [entry for entry in logs if entry["level"] == "SEVERE"], logs
    assert shot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and shot.stat().st_size > 10_000


def test_a_page_with_a_missing_image_is_caught(tmp_path):
    """The check above can fail: a report whose figure file is gone shows a zero natural size and a console
    error (the request fails)."""
    problem = load_problem(TEST_PROBLEMS / "integrator2d.yaml", ["rollout.frames=0"])
    page = Pipeline(problem, cache=Cache(tmp_path / "cache")).report()
    broken = tmp_path / "broken"
    shutil.copytree(page.parent, broken)
    (broken / "terminal.png").unlink()
    driver = _browser(tmp_path)
    try:
        driver.get((broken / page.name).as_uri())
        sizes = driver.execute_script(
            "return Array.from(document.images).map(i => [i.getAttribute('src'), i.naturalWidth])")
        logs = driver.get_log("browser")
    finally:
        driver.quit()
    assert "swarm.gif" not in [src for src, _ in sizes]  # rollout.frames = 0: no animation
    assert dict(sizes)["terminal.png"] == 0
    assert any(entry["level"] == "SEVERE" for entry in logs)
