"""The lap overlays in a real browser: Debian's chromium, headless, on the Rerun web viewer
that ``bbw serve`` supervises (as ``test_dashboard_browser.py``).

- ``bbw replay --rrd`` of a stint: the recording opens on the laps overlaid by distance,
  every lap's colour drawn in the top view (one legend entry per lap file is checked on
  the recording itself by ``tests/sessions/test_replay_corners.py``).
- The dashboard's compare page: two lap sessions compared, the web viewer embedded on
  their overlay recording draws both; two sessions of different laps get the warning and
  no better/worse colours.

Screenshots are saved under the test's tmp dir (their paths are printed: ``pytest -s``).
Every wait is bounded (60 s at most).
"""

from __future__ import annotations

import functools
import http.server
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from playwright.sync_api import Browser, Frame, Page
from playwright.sync_api import expect as pw_expect
from server_harness import ServerProcess, upload, wait_session
from test_dashboard_browser import (
    VIEWPORT,
    WAIT_MS,
    _get_json,
    _near,
    _pixels,
)

from bbw.sessions.cli.main import main
from bbw.sessions.io.rerun_layout import LAP_PALETTE
from tests.sessions.test_replay_corners import write_stint

pytestmark = pytest.mark.slow
#: Pixels of one lap's colour that make a drawn line across the top view (a legend dot
#: alone is ~50).
MIN_LAP_PIXELS = 150


@pytest.fixture(scope="module")
def service(make_server: Callable[..., ServerProcess]) -> Iterator[tuple[str, int]]:
    """The real service with its Rerun viewer: base URL and the viewer's web port."""
    server = make_server(viewer=True)
    deadline = time.monotonic() + WAIT_MS / 1000
    health = _get_json(f"{server.base_url}/health")
    while not health["viewer"].get("running"):
        assert time.monotonic() < deadline, f"the viewer did not start: {health['viewer']}"
        time.sleep(0.5)
        health = _get_json(f"{server.base_url}/health")
    yield server.base_url, int(health["viewer"]["web_port"])


class _CorsHandler(http.server.SimpleHTTPRequestHandler):
    """Static files of a folder, readable by the web viewer's origin."""

    def end_headers(self) -> None:
        self.send_header("Access-Control-Allow-Origin", "*")
        super().end_headers()

    def log_message(self, *args: Any) -> None:  # quiet
        pass


@pytest.fixture()
def file_server(tmp_path: Path) -> Iterator[str]:
    """``tmp_path`` over HTTP on 127.0.0.1 (a free port); its base URL."""
    handler = functools.partial(_CorsHandler, directory=str(tmp_path))
    httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    thread = threading.Thread(target=httpd.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{httpd.server_address[1]}"
    finally:
        httpd.shutdown()
        httpd.server_close()


def _wait_for_laps(target: Page | Frame, shot: Callable[[], bytes], n_laps: int, path: Path,
                   top: tuple[float, float], left_width: float) -> list[int]:
    """Poll the top view until every lap's colour is drawn; screenshot to ``path``."""
    deadline = time.monotonic() + WAIT_MS / 1000
    while True:
        rgb = _pixels(shot())
        height, width = rgb.shape[:2]
        band = rgb[int(top[0] * height): int(top[1] * height), : int(left_width * width)]
        counts = [_near(band, LAP_PALETTE[k], tol=30) for k in range(n_laps)]
        if min(counts) >= MIN_LAP_PIXELS or time.monotonic() > deadline:
            break
        target.wait_for_timeout(1000)
    path.write_bytes(shot())
    print(f"screenshot: {path} (lap colour pixels {counts})")
    assert float(rgb.astype(np.float64).var()) > 100, f"{path} is blank"
    assert min(counts) >= MIN_LAP_PIXELS, (
        f"not every lap is drawn in {path}: pixels of each lap's colour {counts}"
    )
    return counts


def test_replay_recording_opens_on_the_laps_overlaid_by_distance(
    browser: Browser, service: tuple[str, int], file_server: str, tmp_path: Path
) -> None:
    write_stint(tmp_path / "laps", "porto", 3)
    rrd = tmp_path / "porto.rrd"
    assert main(["replay", str(tmp_path / "laps"), "--rrd", str(rrd), "--workers", "2"]) == 0
    _, web_port = service
    context = browser.new_context(viewport=VIEWPORT)
    context.set_default_timeout(WAIT_MS)
    page = context.new_page()
    try:
        page.goto(f"http://127.0.0.1:{web_port}/?url={file_server}/porto.rrd", wait_until="load")
        page.wait_for_selector("canvas", state="visible", timeout=WAIT_MS)
        _wait_for_laps(page, page.screenshot, 3, tmp_path / "replay-overlay.png",
                       top=(0.05, 0.45), left_width=0.6)
    finally:
        context.close()


def test_compare_page_embeds_the_overlay_and_warns_on_different_references(
    browser: Browser, service: tuple[str, int], tmp_path: Path
) -> None:
    base_url, _ = service
    paths = write_stint(tmp_path / "laps", "porto", 2)
    with httpx.Client(base_url=base_url, timeout=30.0) as client:
        lap_ids = [upload(client, p).raise_for_status().json()["id"] for p in paths]
        bodies = [{"lap_id": lap_ids[0]},
                  {"lap_id": lap_ids[0], "set": {"plant.pressure_lag_s": 0.008}},
                  {"lap_id": lap_ids[1]}]
        ids = [client.post("/sessions", json=b).raise_for_status().json()["id"] for b in bodies]
        for sid in ids:
            assert wait_session(client, sid, timeout_s=120.0)["status"] == "done"
    context = browser.new_context(viewport=VIEWPORT)
    context.set_default_timeout(WAIT_MS)
    page = context.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda exc: errors.append(str(exc)))
    try:
        page.goto(f"{base_url}/#compare", wait_until="load")
        pw_expect(page.locator("#health")).to_have_class("health ok", timeout=WAIT_MS)
        pw_expect(page.locator(f"#compare-a option[value='{ids[1]}']")).to_have_count(1)
        # the same lap, slower hydraulics: no warning, the deltas judged, the viewer embedded
        # (the two pressures lie on top of each other: no pixel count tells them apart)
        page.select_option("#compare-a", ids[0])
        page.select_option("#compare-b", ids[1])
        page.click("#compare-btn")
        frame_el = page.locator("#compare-viewer")
        pw_expect(frame_el).to_have_count(1, timeout=WAIT_MS)
        pw_expect(page.locator("#compare-warning")).to_have_count(0)
        assert page.locator("#compare-summary .delta.worse, #compare-summary .delta.better") \
            .count() > 0
        # different laps: the warning, no better/worse colours, both laps drawn apart
        page.select_option("#compare-b", ids[2])
        page.click("#compare-btn")
        pw_expect(page.locator("#compare-warning")).to_contain_text(
            "different lever references", timeout=WAIT_MS)
        assert page.locator("#compare-result .delta.worse, #compare-result .delta.better") \
            .count() == 0
        frame_el = page.locator("#compare-viewer")
        frame_el.scroll_into_view_if_needed()
        frame = frame_el.element_handle().content_frame()
        assert frame is not None
        frame.wait_for_selector("canvas", state="visible", timeout=WAIT_MS)
        _wait_for_laps(frame, lambda: frame_el.screenshot(), 2, tmp_path / "compare-overlay.png",
                       top=(0.0, 0.35), left_width=0.55)
        page.locator("#compare-result").scroll_into_view_if_needed()
        page.screenshot(path=str(tmp_path / "compare-warning.png"))
        print(f"screenshot: {tmp_path / 'compare-warning.png'}")
    finally:
        context.close()
    assert not errors, f"JavaScript errors on the dashboard: {errors}"
