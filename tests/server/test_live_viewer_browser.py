"""The live view in a real browser, from the session's first chunk (issue 13).

The issue's live viewer link opened on empty panes. Reproduced here before the fix: the
web viewer in headless chromium on a loaded machine took in the live stream (50 ms
chunks, one message per entity each) about 20x slower than it came, and after 46 s of
a live lap it showed the lap's first second alone; the live sender now sends the first
chunk at once and then one batch a second (:mod:`bbw.server.viewer_feed`).

A live lap (103 s) is started on the real service with its supervised viewer and the
session's viewer link is opened in Debian's chromium as soon as the API gives it. The
pressure plot must be drawn (the ``sim_time`` timeline has data: an empty pane draws no
line) while the session still runs, and a client of the viewer's proxy must read the
session's rows from its first tick on: every row of the first chunk, so a stream whose
first chunk was lost, or sent after the first tick batch, fails. The screenshot is saved
under the test's tmp dir and named in the assertion.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from playwright.sync_api import Browser
from server_harness import TICK_S, ServerProcess, wait_until
from test_dashboard_browser import MIN_REF_PIXELS, P_REF_RGB, VIEWPORT, WAIT_MS, _near, _pixels
from test_viewer import proxy_sim_times

pytestmark = pytest.mark.slow

CHUNK_TICKS = 10  # BBW_LIVE_CHUNK_TICKS: a 50 ms chunk at 200 Hz


def test_live_view_shows_the_session_from_its_first_chunk(
    browser: Browser, make_server: Callable[..., ServerProcess], tmp_path: Path
) -> None:
    server = make_server(viewer=True)
    with server.client() as client:
        viewer = wait_until(lambda: client.get("/health").json()["viewer"],
                            lambda v: v["running"], timeout_s=60)
        sid = client.post("/sessions", json={"scenario": "lap", "live": True}).json()["id"]
        session = wait_until(lambda: client.get(f"/sessions/{sid}").json(),
                             lambda s: s["viewer_url"] is not None, timeout_s=60,
                             interval_s=0.02)
        assert session["status"] in ("queued", "running"), session  # opened before it runs
        context = browser.new_context(viewport=VIEWPORT)
        page = context.new_page()
        shot = tmp_path / "live-view.png"
        try:
            page.goto(session["viewer_url"], wait_until="load")
            deadline = time.monotonic() + WAIT_MS / 1000
            while True:
                rgb = _pixels(page.screenshot(path=str(shot)))
                height, width = rgb.shape[:2]
                band = rgb[int(0.05 * height): int(0.30 * height), : int(0.75 * width)]
                drawn = _near(band, P_REF_RGB)
                if drawn >= MIN_REF_PIXELS or time.monotonic() > deadline:
                    break
                page.wait_for_timeout(1000)
        finally:
            context.close()
        now = client.get(f"/sessions/{sid}").json()
        print(f"screenshot: {shot} ({drawn} p_ref pixels at {now['progress_t_s']} s)")
        assert drawn >= MIN_REF_PIXELS, (
            f"no pressure line in the live view {shot}: {drawn} p_ref-orange pixels"
            f" in the top view (want >= {MIN_REF_PIXELS})"
        )
        assert now["status"] == "running", f"the lap ended before {shot} was drawn"
        times = proxy_sim_times(viewer["grpc_port"], tmp_path / "live.rrd", sid, after_s=1.0)
        client.post(f"/sessions/{sid}/stop", timeout=60)
    first_chunk = np.arange(CHUNK_TICKS) * TICK_S
    assert times.size > CHUNK_TICKS, times
    np.testing.assert_allclose(times[:CHUNK_TICKS], first_chunk, atol=1e-9,
                               err_msg="the live stream lacks rows of its first chunk")
