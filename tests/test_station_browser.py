"""The operator station's page in a real browser: Chromium (through Playwright) against a real
`cell serve` on the simulated cell.

It opens the page with the control token in the address's fragment, starts 2 cycles with the
page's own controls, and checks what the operator would see: the tree's nodes changed colour
while the cycles ran, the cycles counter and table filled in, both camera images loaded, a
recorded run replays in the same tree view and the page goes back to live, and the page says
"disconnected" once the server is gone. A screenshot is saved under pytest's tmp folder (and
copied to $CELL_STATION_SCREENSHOT when that is set, e.g. to refresh docs/station.png).

Needs Debian's `chromium` at /usr/bin/chromium (scripts/setup.sh installs it as root) and the
`playwright` package; it is skipped, saying which is missing, without them. Playwright's own
browser download (`playwright install`) is never used: the cell has no internet.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--headless=new",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]
REPO = Path(__file__).resolve().parents[1]
TOKEN = "browser-test-token"
CYCLES = 2

if not CHROMIUM.exists():
    pytest.skip(
        f"{CHROMIUM} is missing: install Debian's chromium (apt-get install chromium; "
        "scripts/setup.sh does it when run as root)",
        allow_module_level=True,
    )
try:
    from playwright.sync_api import Page, sync_playwright
except ImportError:
    pytest.skip(
        "playwright is not installed: pip install -e '.[test]' (its browser download is not needed)",
        allow_module_level=True,
    )


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _get(url: str) -> Any:
    with urllib.request.urlopen(url, timeout=5) as answer:
        return json.loads(answer.read())


class Station:
    def __init__(self, proc: subprocess.Popen[bytes], base: str, log: Path) -> None:
        self.proc, self.base, self.log = proc, base, log

    def output(self) -> str:
        return self.log.read_text(encoding="utf-8", errors="replace")[-4000:]

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()  # SIGTERM: `cell serve` stops the cell and closes it
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)


@pytest.fixture
def station(tmp_path: Path) -> Iterator[Station]:
    """A real `cell serve` on a free loopback port, with a small bin, logging its run into a run
    folder of its own --runs-dir (so the page can replay it)."""
    port = _free_port()
    runs = tmp_path / "runs"
    log = tmp_path / "serve.log"
    env = {**os.environ, "CELL_TOKEN": TOKEN, "PYTHONUNBUFFERED": "1"}
    cmd = [sys.executable, "-m", "cell", "serve", "--config", str(REPO / "config/sim.yaml")]
    cmd += ["--host", "127.0.0.1", "--port", str(port), "--runs-dir", str(runs)]
    cmd += ["--log-dir", str(runs / "station-run"), "--bin-count", "30", "--seed", "0"]
    with log.open("wb") as out:
        proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=out, stderr=subprocess.STDOUT)
    st = Station(proc, f"http://127.0.0.1:{port}", log)
    try:
        deadline = time.monotonic() + 180
        while True:
            if proc.poll() is not None:
                pytest.fail(f"cell serve exited with {proc.returncode}:\n{st.output()}")
            try:
                _get(f"{st.base}/api/status")
                break
            except (urllib.error.URLError, ConnectionError, TimeoutError):
                if time.monotonic() > deadline:
                    pytest.fail(f"cell serve did not answer /api/status in 180 s:\n{st.output()}")
                time.sleep(0.5)
        yield st
    finally:
        st.stop()


def _statuses_seen(page: Page) -> set[str]:
    return set(page.evaluate("Array.from(window.__seen)"))


def test_station_page_runs_two_cycles(station: Station, tmp_path: Path) -> None:
    errors: list[str] = []
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        try:
            page = browser.new_page(viewport={"width": 1400, "height": 900})
            page.on("pageerror", lambda exc: errors.append(str(exc)))
            page.goto(f"{station.base}/#token={TOKEN}")

            # The tree, drawn once from /api/tree; the token taken from the fragment.
            page.wait_for_function("document.querySelectorAll('#tree .node').length > 20", timeout=30_000)
            names = page.eval_on_selector_all("#tree .node", "rows => rows.map(r => r.dataset.name)")
            tree = _get(f"{station.base}/api/tree")
            assert sorted(names) == sorted(n["name"] for n in tree["nodes"])
            assert names[0] == tree["root"]
            assert "token" not in page.evaluate("location.href"), "the token stays out of the address bar"
            assert page.is_visible("#token-ok") and not page.is_visible("#token-form")
            page.wait_for_function("document.getElementById('conn').textContent === 'connected'")
            assert page.inner_text("#mode") == "LIVE"

            # Record every status a node takes from now on.
            page.evaluate(
                """() => {
                  window.__seen = new Set();
                  new MutationObserver((changes) => {
                    for (const c of changes) {
                      if (c.target.classList.contains('node')) window.__seen.add(c.target.dataset.st);
                    }
                  }).observe(document.getElementById('tree'),
                             {attributes: true, subtree: true, attributeFilter: ['data-st']});
                }"""
            )

            page.fill("#cycles-n", str(CYCLES))
            page.click("#btn-start")
            page.wait_for_function(
                f"document.getElementById('c-cycles').textContent === '{CYCLES}'", timeout=240_000
            )
            page.wait_for_function("document.getElementById('state').textContent === 'idle'", timeout=60_000)
            assert "sent" in page.inner_text("#control-msg")

            seen = _statuses_seen(page)
            assert {"RUNNING", "SUCCESS"} <= seen, f"node statuses seen during the run: {seen}"

            # Both cameras show a frame (the page keeps polling after the run).
            page.wait_for_function(
                "['cam-bin', 'cam-tray'].every(id => { const i = document.getElementById(id);"
                " return !i.hidden && i.complete && i.naturalWidth > 0; })",
                timeout=30_000,
            )
            assert page.evaluate("document.getElementById('cam-tray').naturalHeight") > 0

            # The table and the counters.
            rows = page.locator("#cycles tbody tr:not(.empty)")
            assert rows.count() == CYCLES
            outcomes = page.eval_on_selector_all("#cycles tbody .pill", "ps => ps.map(p => p.textContent)")
            records = _get(f"{station.base}/api/cycles")
            assert sorted(outcomes) == sorted(r["outcome"] for r in records)
            assert page.inner_text("#c-mean").endswith(" s")
            assert page.locator("#chart-hist rect.bar").count() > 0
            assert page.locator("#chart-stage rect.bar").count() > 0

            shot = tmp_path / "station.png"
            page.mouse.move(5, 5)
            page.screenshot(path=str(shot))
            assert shot.stat().st_size > 10_000
            if os.environ.get("CELL_STATION_SCREENSHOT"):
                shutil.copyfile(shot, os.environ["CELL_STATION_SCREENSHOT"])

            # Replay this server's own run folder in the same tree view, then back to live.
            page.click("#run-refresh")
            page.wait_for_function(
                "Array.from(document.querySelectorAll('#run-select option'))"
                ".some(o => o.value === 'station-run')"
            )
            page.select_option("#run-select", "station-run")
            page.click("#run-load")
            page.wait_for_function("document.getElementById('mode').textContent.startsWith('REPLAY')")
            assert page.is_visible("#replay-strip") and page.is_visible("#run-live")
            page.eval_on_selector(
                "#r-slider",
                "s => { s.value = Math.floor(s.max / 2); s.dispatchEvent(new Event('input')); }",
            )
            page.wait_for_function("document.getElementById('r-pos').textContent.startsWith('tick ')")
            page.wait_for_function("document.querySelectorAll('#tree .node.st-RUNNING').length > 0")
            middle = page.evaluate("Number(document.getElementById('r-slider').value)")
            page.click("#r-next")
            page.wait_for_function(f"Number(document.getElementById('r-slider').value) === {middle + 1}")
            page.click("#run-live")
            assert page.inner_text("#mode") == "LIVE"
            assert not page.is_visible("#replay-strip")

            # The stream drops: the page says so.
            station.stop()
            page.wait_for_function(
                "document.getElementById('conn').textContent.startsWith('disconnected')", timeout=30_000
            )
            assert not errors, f"errors in the page: {errors}"
        finally:
            browser.close()
