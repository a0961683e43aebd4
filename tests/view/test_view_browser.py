"""The live view in a real headless chromium (DevTools protocol): offline, the panels, a run
followed as it is measured, a fault shown as it happens, the values equal to ``export``'s."""

from __future__ import annotations

import csv
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from sequences.runner import execute, prepare_new

from .cdp import Browser

pytestmark = [pytest.mark.browser, pytest.mark.slow]
REPO = Path(__file__).resolve().parents[2]
READY = "document.body && document.body.dataset.ready === '1' && +document.body.dataset.polls"
#: the page's text of each point's BSDF (the values table), keyed by (phase, field)
VALUES_JS = """Array.from(document.querySelectorAll('#values-table tbody tr')).map(
  (r) => [r.dataset.phase, +r.dataset.field, r.querySelector('.bsdf').textContent])"""


def _history(b: Browser) -> list[tuple[str, int]]:
    text = b.js("document.body.dataset.history || ''")
    return [(s.split(":")[0], int(s.split(":")[1])) for s in text.split()]


def _local_only(b: Browser, port: int) -> None:
    outside = [u for u in b.requests if not u.startswith((f"http://127.0.0.1:{port}/",
                                                          "data:", "blob:"))]
    assert b.requests and not outside, outside


def _static_sources_local(b: Browser) -> None:
    srcs = b.js("Array.from(document.querySelectorAll('[src],[href]')).map("
                "(e) => e.getAttribute('src') || e.getAttribute('href'))")
    assert not [s for s in srcs if s.startswith(("http:", "https:", "//"))], srcs


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    run_dir = tmp_path_factory.mktemp("view-browser") / "demo"
    assert execute(prepare_new("demo", None, run_dir, seed=3), console=None).state == "finished"
    return run_dir


def test_page_loads_offline_with_its_panels(demo_run: Path, serve, browser: Browser,  # type: ignore[no-untyped-def]
                                            tmp_path: Path) -> None:
    server = serve(demo_run)
    browser.open(server.url())
    browser.wait_for(READY + " && document.body.dataset.points === '16'")
    _local_only(browser, server.port)
    _static_sources_local(browser)
    figures = browser.js("""(() => { const out = [];
      for (const m of Bokeh.documents[0].all_models) {
        if (m.name && m.name.startsWith('figure:')) out.push({name: m.name,
          visible: m.visible, y: m.y_scale.type, x_label: m.below[0].axis_label,
          y_label: m.left[0].axis_label, title: m.title.text,
          legend: m.right.filter((r) => r.type === 'Legend').length,
          series: new Set(m.renderers.map((r) => r.data_source.data.series || []).flat()).size});
      } return out; })()""")
    bsdf = sorted((f for f in figures if f["name"].startswith("figure:bsdf:")),
                  key=lambda f: f["title"])
    shown = [f for f in bsdf if f["visible"]]
    # demo: 4 incidences (θi 0, 30, 45, 70), φs = 180 only; the "other" panel stays hidden
    assert [f["title"] for f in shown] == [f"acquire: θi = {t}°, φi = 0°" for t in
                                           (0, 30, 45, 70)]
    assert all(f["y"] == "LogScale" and f["x_label"] == "θs (deg)" and f["legend"] == 1
               and f["y_label"] == "BSDF (sr⁻¹)" and f["series"] == 1 for f in shown)
    assert browser.js("document.body.dataset.plotted") == "16"
    assert "component RMS" in browser.js("document.getElementById('calibration-stat')"
                                          ".textContent")
    from bsdf_instrument.view.page import PANELS

    for panel in PANELS:  # one screenshot per panel, the panel alone
        browser.open(server.url() + f"?panel={panel}")
        browser.wait_for(READY + " && document.body.dataset.points === '16'")
        assert browser.js(f"getComputedStyle(document.getElementById('{panel}')).display"
                          ) == "block"
        shot = browser.screenshot(tmp_path / f"view-{panel}.png")
        assert shot.stat().st_size > 1000
    _local_only(browser, server.port)


def test_the_values_table_keeps_the_latest_rows_and_says_so(  # type: ignore[no-untyped-def]
        demo_run: Path, serve, browser: Browser) -> None:
    """A run with more points than the table keeps (``max_rows``): the latest points in
    storage order, a note with the count, and the plots still have every point."""
    from bsdf_instrument.store import RunStore

    server = serve(demo_run, page_kw={"max_rows": 5})
    browser.open(server.url())
    browser.wait_for(READY + " && document.body.dataset.points === '16'")
    shown = [(phase, field) for phase, field, _ in browser.js(VALUES_JS)]
    with RunStore.open(demo_run, read_only=True) as store:
        stored, _ = store.points_after(0)
    assert shown == [(p.phase, p.field_index) for p in stored][-5:]
    assert browser.js("document.getElementById('values-note').textContent") == (
        "the latest 5 of 16 points; bsdf-bench export writes them all")
    assert browser.js("document.body.dataset.plotted") == "16"


def test_a_fault_injected_mid_run_shows_as_it_happens(tmp_path: Path, serve,  # type: ignore[no-untyped-def]
                                                      browser: Browser) -> None:
    from tests.reliability.helpers import ScriptedInjector

    # the robot's 30th move is in the acquisition at seed 5 (tests/reliability/
    # test_operator_pause.py): a protective stop, the run pauses for the operator
    inj = ScriptedInjector("robot", "move_to", "protective_stop", nth=30)
    prepared = prepare_new("demo", None, tmp_path / "run", seed=5, injector=inj,
                           time_scale=0.02)
    server = serve(prepared.run_dir)
    browser.open(server.url())
    browser.wait_for(READY)
    result: dict[str, str] = {}
    t = threading.Thread(target=lambda: result.setdefault(
        "state", execute(prepared, console=None).state))
    t.start()
    try:
        events = browser.wait_for(
            "(() => { const e = Array.from(document.querySelectorAll('#notice-list li'))"
            ".map((li) => li.dataset.event); return e.includes('operator_needed') && e; })()",
            timeout_s=300)
    finally:
        t.join(300)
    assert result["state"] == "paused" and inj.fired
    assert "fault_injected" in events and "operator_needed" in events
    text = browser.js("document.getElementById('notice-list').textContent")
    assert "protective_stop" in text
    browser.wait_for("document.body.dataset.status === 'paused'")
    seen = [n for _, n in _history(browser)]
    assert seen[0] == 0 and 0 < seen[-1] < 16  # points came while the page watched
    browser.screenshot(tmp_path / "view-notices-fault.png")


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "bsdf_instrument.cli.main", *args]


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": os.pathsep.join(
        [str(REPO), *filter(None, [os.environ.get("PYTHONPATH")])])}


@pytest.mark.soak  # a whole full-bsdf run in real time (~40 s): .ci/run's soak step
@pytest.mark.timeout(900)
def test_view_latest_follows_a_full_bsdf_run_and_shows_the_export_values(  # must-show, issue 16
        tmp_path: Path, browser: Browser) -> None:
    env = _env()
    run = subprocess.Popen(_cli("run", "full-bsdf", "--quiet", "--time-scale", "0.01"),
                           cwd=tmp_path, env=env, stdout=subprocess.PIPE,
                           stderr=subprocess.PIPE, text=True)
    view = None
    try:
        for _ in range(600):  # until `run` has created its folder under runs/
            if list(tmp_path.glob("runs/*/metadata.json")) or run.poll() is not None:
                break
            time.sleep(0.1)
        view = subprocess.Popen(_cli("view", "--latest", "--interval", "0.2"), cwd=tmp_path,
                                env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                text=True)
        assert view.stdout is not None
        url = view.stdout.readline().strip()
        assert url.startswith("http://127.0.0.1:"), (url, view.stderr.read()
                                                     if view.poll() is not None else "")
        browser.open(url)
        browser.wait_for(READY, timeout_s=300)
        browser.wait_for("document.body.dataset.status === 'finished' && "
                         "document.body.dataset.points === '280'", timeout_s=800,
                         every_s=1.0)
        _, err = run.communicate(timeout=120)
        assert run.returncode == 0, err[-2000:]
        history = _history(browser)
        growing = sorted({n for status, n in history if status == "running" and 0 < n < 280})
        assert len(growing) >= 3, history  # the page saw the count grow while it ran
        counts = [n for _, n in history]
        assert counts == sorted(counts)
        port = int(url.split(":")[2].split("/")[0])
        _local_only(browser, port)
        run_dir = next(tmp_path.glob("runs/*"))
        exported = subprocess.run(_cli("export", str(run_dir)), cwd=tmp_path, env=env,
                                  capture_output=True, text=True, check=True).stdout.strip()
        with open(exported, newline="") as f:
            rows = {(r["phase"], int(r["field_index"])): float(r["bsdf_sr-1"])
                    for r in csv.DictReader(f)}
        from bsdf_instrument.view.page import BSDF_DIGITS

        shown = {(phase, field): text for phase, field, text in browser.js(VALUES_JS)}
        assert len(shown) == len(rows) == 280
        differ = [(k, shown[k], v) for k, v in rows.items()
                  if float(shown[k]) != float(f"{v:.{BSDF_DIGITS}g}")]
        assert not differ, differ[:5]
        for panel in ("status", "bsdf", "orientation"):
            browser.open(url + f"?panel={panel}")
            browser.wait_for(READY + " && document.body.dataset.points === '280'")
            browser.screenshot(tmp_path / f"full-bsdf-{panel}.png")
    finally:
        for proc in (view, run):
            if proc is not None and proc.poll() is None:
                proc.terminate()
                proc.wait(30)
    assert view is not None and view.returncode == 0  # SIGTERM ends the view quietly
