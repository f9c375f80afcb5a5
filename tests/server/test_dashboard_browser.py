"""The dashboard in a real browser: Debian's chromium, headless, driven by playwright-python.

The real service (:func:`bbw.server.app.create_app`) runs under uvicorn in a subprocess on a
free port of 127.0.0.1, with a temporary data directory and the supervised Rerun viewer
(the ``make_server`` fixture of ``conftest.py``).
The browser loads the dashboard, starts a ``step`` session from the form and sees it reach
``done`` with its KPIs in the table, uploads a corrupt lap (the server's reason is shown)
and a generated one (it is listed), replays it as a batch and sees the batch finish,
then follows the session's link into the Rerun web viewer and waits until the pressure
plot is drawn: the software rasteriser (SwiftShader) renders the viewer's WebGL canvas
headless (docs/design.md §4.8).

Screenshots are saved under ``artifacts/dashboard/`` at the repository root (gitignored;
``BBW_ARTIFACTS_DIR`` chooses another folder) and their paths are printed (``pytest -s``).
Every wait is bounded (60 s at most). The module is skipped, with the reason, when
chromium or playwright is missing: ``.ci/install-browser.sh`` installs both.
"""

from __future__ import annotations

import io
import json
import os
import time
import urllib.error
import urllib.request
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from playwright.sync_api import Browser, Page
from playwright.sync_api import expect as pw_expect
from server_harness import CHROMIUM, ServerProcess

from bbw.sessions.io.lever import write_lever_mcap
from bbw.sessions.lapgen import generate_lap, get_rider, riders

REPO = Path(__file__).resolve().parents[2]
WAIT_MS = 60_000  # the longest any single wait may take
VIEWPORT = {"width": 1400, "height": 900}
# Okabe-Ito colours of the pressure series (bbw.sessions.io.rerun_output): reference, measured.
P_REF_RGB = (230, 159, 0)
P_RGB = (0, 114, 178)
MIN_REF_PIXELS = 300  # a line across the plot is > 1000 px; its legend dot ~ 50
MIN_MEASURED_PIXELS = 100

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module", autouse=True)
def _chromium_is_installed() -> None:
    # a hard dependency of this test: .ci/install-browser.sh installs it (never a skip)
    assert Path(CHROMIUM).exists(), (
        f"{CHROMIUM} is missing: run .ci/install-browser.sh (apt-get install chromium)"
    )


# --------------------------------------------------------------------------- helpers


def _get_json(url: str, timeout_s: float = 5.0) -> Any:
    with urllib.request.urlopen(url, timeout=timeout_s) as response:
        return json.loads(response.read())


def _artifacts_dir() -> Path:
    folder = Path(os.environ.get("BBW_ARTIFACTS_DIR", REPO / "artifacts" / "dashboard"))
    folder.mkdir(parents=True, exist_ok=True)
    return folder


def _screenshot(page: Page, name: str, *, full_page: bool = False) -> Path:
    path = _artifacts_dir() / f"{name}.png"
    page.screenshot(path=str(path), full_page=full_page)
    print(f"screenshot: {path}")
    return path


def _pixels(png: bytes) -> np.ndarray:
    from PIL import Image

    with Image.open(io.BytesIO(png)) as image:
        return np.asarray(image.convert("RGB"), dtype=np.int16)


def _near(rgb: np.ndarray, colour: tuple[int, int, int], tol: int = 40) -> int:
    """Pixels within ``tol`` (per channel) of ``colour``."""
    return int(np.all(np.abs(rgb - np.array(colour, dtype=np.int16)) <= tol, axis=-1).sum())


def _lap_file(folder: Path) -> Path:
    """A generated lap of valle, cut after its first three braking events (≈ 10-20 s)."""
    rider = get_rider(riders()[0].name)
    lap = generate_lap("valle", lap_index=0, rider=rider, rng=np.random.default_rng(7),
                       rate_hz=200.0)
    end_s = lap.braking_events[min(2, len(lap.braking_events) - 1)].t_end_s + 0.3
    keep = lap.t_s < end_s
    path = folder / "valle-short.mcap"
    write_lever_mcap(path, lap.t_s[keep], lap.p_ref_bar[keep],
                     metadata={"track": lap.track, "lap": "0", "rider": lap.rider})
    return path


# --------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def service(make_server: Callable[..., ServerProcess]) -> str:
    """The real service with the Rerun viewer, under uvicorn (conftest.py); its base URL."""
    server = make_server(viewer=True)
    health = _get_json(f"{server.base_url}/health")
    deadline = time.monotonic() + WAIT_MS / 1000
    while not health["viewer"].get("running"):
        if time.monotonic() > deadline:
            pytest.fail(f"the Rerun viewer did not start in 60 s: {health['viewer']}\n"
                        f"{server.log()}")
        time.sleep(0.5)
        health = _get_json(f"{server.base_url}/health")
    print(f"server log: {server.log_path}")
    return server.base_url



@pytest.fixture(scope="module")
def dashboard(browser: Browser, service: str) -> Iterator[Page]:
    """The dashboard page, kept open across the tests of this module."""
    context = browser.new_context(viewport=VIEWPORT)
    context.set_default_timeout(WAIT_MS)
    page = context.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda exc: errors.append(str(exc)))
    page.goto(f"{service}/", wait_until="load")
    pw_expect(page.locator("#health")).to_have_class("health ok", timeout=WAIT_MS)
    yield page
    context.close()
    assert not errors, f"JavaScript errors on the dashboard: {errors}"


@pytest.fixture(scope="module")
def step_session(dashboard: Page, service: str) -> dict[str, Any]:
    """A ``step`` session started from the form and finished; its JSON from the API."""
    page = dashboard
    page.check("#source-scenario")
    page.select_option("#scenario", "step")
    page.click("#start-session")
    pw_expect(page.locator("#session-form-msg")).to_contain_text("accepted", timeout=WAIT_MS)
    session_id = page.locator("#session-form-msg").get_attribute("data-session-id")
    assert session_id
    row = page.locator(f"#sessions-body tr[data-session-id='{session_id}']")
    pw_expect(row).to_have_attribute("data-status", "done", timeout=WAIT_MS)
    return _get_json(f"{service}/sessions/{session_id}")


# --------------------------------------------------------------------------- tests


def test_dashboard_page_lists_forms_with_units(dashboard: Page) -> None:
    page = dashboard
    headers = page.locator("#sessions-table thead th").all_inner_texts()
    for header in ("MSE [bar²]", "Max overshoot [%]", "Mean delay [ms]",
                   "Max dead-zone crossing [ms]"):
        assert header in headers
    # the scenario list and the parameter rows came from the API, with units and bounds
    assert "step" in page.locator("#scenario option").all_inner_texts()[0]
    page.click("#overrides summary")
    x_dz = page.locator("input.param[data-name='plant.x_dz_mm']")
    assert x_dz.get_attribute("min") == "0" and x_dz.get_attribute("max") == "10"
    assert x_dz.get_attribute("step") == "any"
    row = page.locator("#param-body tr[data-name='plant.x_dz_mm']")
    assert "mm" in row.inner_text() and "[0, 10]" in row.inner_text()
    _screenshot(page, "01-dashboard-empty", full_page=True)
    page.click("#overrides summary")


def test_static_files_are_served_by_name_only(service: str) -> None:
    with urllib.request.urlopen(f"{service}/static/dashboard.js", timeout=10) as response:
        assert response.headers["Content-Type"].startswith("text/javascript")
    for name in ("..%2Fdashboard.py", "..%2F..%2Fpyproject.toml", "nope.js", "%2Fetc%2Fpasswd"):
        with pytest.raises(urllib.error.HTTPError) as info:
            urllib.request.urlopen(f"{service}/static/{name}", timeout=10)
        assert info.value.code == 404, name


def test_start_session_reaches_done_with_kpis(
    dashboard: Page, step_session: dict[str, Any]
) -> None:
    page = dashboard
    assert step_session["status"] == "done"
    row = page.locator(f"#sessions-body tr[data-session-id='{step_session['id']}']")
    for key in ("mse_bar2", "max_overshoot_pct", "mean_delay_ms"):
        shown = row.locator(f"td[data-kpi='{key}']").inner_text()
        value = float(shown)
        assert value == pytest.approx(step_session["kpis"][key], rel=1e-3, abs=1e-3), key
    assert float(row.locator("td[data-kpi='max_dead_zone_crossing_ms']").inner_text()) > 0
    # the supervisor reported nothing on a healthy step run (issue 6)
    assert row.locator("td[data-kpi='faults']").inner_text() == "none"
    links = row.locator(".downloads a")
    hrefs = [links.nth(k).get_attribute("href") for k in range(links.count())]
    assert [h.rsplit("/", 1)[-1] for h in hrefs] == [
        "telemetry.mcap", "telemetry.csv", "recording.rrd"
    ]
    _screenshot(page, "02-session-done", full_page=True)


def test_out_of_range_override_shows_the_servers_message(dashboard: Page) -> None:
    page = dashboard
    page.click("#overrides summary")
    field = page.locator("input.param[data-name='plant.x_dz_mm']")
    # bypass the browser's own min/max check to see the server's reason
    field.evaluate("e => { e.removeAttribute('max'); e.value = '50'; }")
    page.click("#start-session")
    message = page.locator("#session-form-msg")
    pw_expect(message).to_contain_text("422", timeout=WAIT_MS)
    pw_expect(message).to_contain_text("plant.x_dz_mm")
    _screenshot(page, "03-override-rejected")
    page.click("#param-reset")
    page.click("#overrides summary")


def test_lap_upload_and_batch(dashboard: Page, tmp_path: Path) -> None:
    page = dashboard
    page.locator("#lap-upload").scroll_into_view_if_needed()
    good = _lap_file(tmp_path)
    broken = tmp_path / "broken.mcap"
    broken.write_bytes(good.read_bytes()[: good.stat().st_size // 2])

    page.set_input_files("#lap-file", str(broken))
    page.click("#lap-upload-btn")
    message = page.locator("#lap-upload-msg")
    pw_expect(message).to_contain_text("Rejected: 422", timeout=WAIT_MS)
    _screenshot(page, "04-lap-rejected")

    page.set_input_files("#lap-file", str(good))
    page.click("#lap-upload-btn")
    pw_expect(message).to_contain_text("stored", timeout=WAIT_MS)
    lap_row = page.locator("#laps-body tr[data-lap-id]")
    pw_expect(lap_row).to_have_count(1, timeout=WAIT_MS)
    assert "valle" in lap_row.inner_text()

    lap_row.locator("input[name=batch-lap]").check()
    page.click("#batch-submit")
    pw_expect(page.locator("#batch-msg")).to_contain_text("accepted", timeout=WAIT_MS)
    batch_row = page.locator("#batches-body tr[data-batch-id]").first
    pw_expect(batch_row).to_have_attribute("data-status", "done", timeout=WAIT_MS)
    pw_expect(batch_row).to_contain_text("1 / 1")
    batch_row.locator("button").click()
    pw_expect(page.locator("#batch-results tbody tr")).to_have_count(1, timeout=WAIT_MS)
    _screenshot(page, "05-lap-and-batch", full_page=True)


def _wait_for_pressure_plot(viewer: Page, name: str) -> None:
    """Wait until the viewer's top view shows both pressure lines; screenshot it."""
    viewer.set_viewport_size(VIEWPORT)
    viewer.wait_for_selector("canvas", state="visible", timeout=WAIT_MS)
    # The viewer (wasm + WebGL on SwiftShader) takes a few seconds to fetch the recording
    # and draw: poll the pixels of the top view (the pressure plot of the default
    # blueprint) until the orange reference line and the blue measured line show. The
    # measured line lies under the reference wherever it tracks, so less of it shows.
    height, width = VIEWPORT["height"], VIEWPORT["width"]
    deadline = time.monotonic() + WAIT_MS / 1000
    while True:
        rgb = _pixels(viewer.screenshot())
        band = rgb[int(0.05 * height): int(0.30 * height), : int(0.75 * width)]
        counts = _near(band, P_REF_RGB), _near(band, P_RGB)
        drawn = counts[0] >= MIN_REF_PIXELS and counts[1] >= MIN_MEASURED_PIXELS
        if drawn or time.monotonic() > deadline:
            break
        viewer.wait_for_timeout(1000)
    path = _screenshot(viewer, name)
    variance = float(rgb.astype(np.float64).var())
    print(f"{name}: pixel variance {variance:.0f}, p_ref/p pixels in the top view {counts}")
    assert variance > 100, f"the viewer screenshot {path} is blank (variance {variance:.1f})"
    assert drawn, (
        f"no pressure plot in {path}: {counts[0]} p_ref-orange and {counts[1]} p-blue pixels "
        f"in the top view (want >= {MIN_REF_PIXELS} and >= {MIN_MEASURED_PIXELS})"
    )


def test_viewer_link_renders_the_pressure_plot(
    dashboard: Page, step_session: dict[str, Any]
) -> None:
    """The session's link opens the web viewer on the live stream; its pressure plot draws."""
    page = dashboard
    link = page.locator(
        f"#sessions-body tr[data-session-id='{step_session['id']}'] a.viewer-link"
    )
    pw_expect(link).to_have_count(1, timeout=WAIT_MS)
    assert link.get_attribute("href") == step_session["viewer_url"]
    with page.context.expect_page(timeout=WAIT_MS) as opened:
        link.click()
    viewer = opened.value
    try:
        _wait_for_pressure_plot(viewer, "07-rerun-viewer-live")
    finally:
        viewer.close()


def test_recording_link_renders_the_pressure_plot(
    dashboard: Page, step_session: dict[str, Any]
) -> None:
    """The recording link opens the web viewer on the session's recording.rrd."""
    page = dashboard
    link = page.locator(
        f"#sessions-body tr[data-session-id='{step_session['id']}'] a.recording-link"
    )
    pw_expect(link).to_have_count(1, timeout=WAIT_MS)
    with page.context.expect_page(timeout=WAIT_MS) as opened:
        link.click()
    viewer = opened.value
    try:
        _wait_for_pressure_plot(viewer, "08-rerun-viewer-recording")
    finally:
        viewer.close()


def test_compare_two_sessions(dashboard: Page, step_session: dict[str, Any]) -> None:
    page = dashboard
    page.check("#source-scenario")
    page.select_option("#scenario", "step")
    page.click("#overrides summary")
    page.fill("input.param[data-name='plant.pressure_lag_s']", "0.008")
    page.click("#start-session")
    pw_expect(page.locator("#session-form-msg")).to_contain_text("accepted", timeout=WAIT_MS)
    page.click("#param-reset")
    page.click("#overrides summary")
    candidate = page.locator("#session-form-msg").get_attribute("data-session-id")
    assert candidate and candidate != step_session["id"]
    row = page.locator(f"#sessions-body tr[data-session-id='{candidate}']")
    pw_expect(row).to_have_attribute("data-status", "done", timeout=WAIT_MS)
    page.select_option("#compare-a", step_session["id"])
    page.select_option("#compare-b", candidate)
    page.click("#compare-btn")
    events = page.locator("#compare-events tbody tr")
    pw_expect(events).to_have_count(len(step_session["events"]), timeout=WAIT_MS)
    assert "MSE [bar²]" in page.locator("#compare-summary").inner_text()
    first = events.first.locator("td[data-kpi='mse_bar2']").inner_text()
    assert "→" in first and "Δ" in first, first
    page.locator("#compare-result").scroll_into_view_if_needed()
    _screenshot(page, "09-compare")


def test_live_session_parameter_change_and_stop(dashboard: Page, service: str) -> None:
    """A live session: a parameter change from the panel is applied, Stop ends it."""
    page = dashboard
    page.check("#source-scenario")
    page.select_option("#scenario", "adaptation")  # 12.2 s at wall-clock pace
    page.check("#live")
    page.click("#start-session")
    message = page.locator("#session-form-msg")
    pw_expect(message).to_contain_text("accepted", timeout=WAIT_MS)
    page.uncheck("#live")
    session_id = message.get_attribute("data-session-id")
    row = page.locator(f"#sessions-body tr[data-session-id='{session_id}']")
    pw_expect(row).to_have_attribute("data-status", "running", timeout=WAIT_MS)

    page.click("#live-panel summary")
    pw_expect(page.locator(f"#live-session option[value='{session_id}']")).to_have_count(1)
    page.select_option("#live-session", session_id)
    page.select_option("#live-param", "estimator.forgetting")
    page.fill("#live-value", "0.99")
    page.click("#live-form button[type=submit]")
    live_msg = page.locator("#live-msg")
    pw_expect(live_msg).to_contain_text("estimator.forgetting", timeout=WAIT_MS)
    pw_expect(live_msg).to_contain_text("Applied")
    _screenshot(page, "10-live-session")

    row.locator("button", has_text="Stop").click()
    pw_expect(row).to_have_attribute("data-status", "done", timeout=WAIT_MS)
    pw_expect(row).to_contain_text("stopped")
    session = _get_json(f"{service}/sessions/{session_id}")
    assert session["stopped"] is True
    changes = session["parameter_changes"]
    assert [(c["name"], c["new"]) for c in changes] == [("estimator.forgetting", 0.99)]
    assert 0 < changes[0]["t_s"] < session["duration_s"]
    page.click("#live-panel summary")


def test_api_token_from_the_page(
    browser: Browser, make_server: Callable[..., ServerProcess]
) -> None:
    """With BBW_API_TOKEN set, a submit without the token shows the 401 and a hint; the
    token entered in the page (kept in sessionStorage) is sent as a bearer token."""
    server = make_server(api_token="dash-secret", viewer=False)
    context = browser.new_context(viewport=VIEWPORT)
    context.set_default_timeout(WAIT_MS)
    page = context.new_page()
    try:
        page.goto(f"{server.base_url}/", wait_until="load")
        pw_expect(page.locator("#health")).to_have_class("health ok", timeout=WAIT_MS)
        page.select_option("#scenario", "step")
        page.click("#start-session")
        message = page.locator("#session-form-msg")
        pw_expect(message).to_contain_text("401", timeout=WAIT_MS)
        pw_expect(message).to_contain_text("API token")
        page.click(".token summary")
        page.fill("#token-input", "dash-secret")
        page.click("#token-form button[type=submit]")
        assert page.evaluate("sessionStorage.getItem('bbw.apiToken')") == "dash-secret"
        page.click("#start-session")
        pw_expect(message).to_contain_text("accepted", timeout=WAIT_MS)
        _screenshot(page, "11-token")
    finally:
        context.close()
