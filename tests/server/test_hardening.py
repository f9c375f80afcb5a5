"""Hardening, second round (issue 14): no web page can drive the service, no single request
can stall it, no race runs a session twice, and it answers on ``[::1]``.

Each test runs against a real server (:mod:`server_harness`) and failed before the fix:
cross-origin uploads were stored, a body of 110,000 unknown keys made a 21 MB 422 and
held the event loop for seconds, strings were coerced to numbers and booleans, two
concurrent resubmits both won, ten concurrent stops all answered 200, and ``bbw serve
--host ::1`` answered 400 to everything.
"""

from __future__ import annotations

import json
import re
import sqlite3
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from datetime import datetime
from pathlib import Path

import httpx
import pytest
from server_harness import (
    PYTHON,
    ServerProcess,
    free_port,
    server_env,
    upload,
    wait_session,
    wait_until,
)

from bbw.server.errors import MAX_PROBLEMS, storage_failure
from bbw.server.security import JSON_BODY_LIMIT, JSON_MAX_KEYS

TOKEN = "harden-token"
ANY_ID = "0" * 32
EVIL = "http://evil.example"


def _mutating_routes(client: httpx.Client) -> list[tuple[str, str]]:
    spec = client.get("/openapi.json").json()
    return [
        (method.upper(), re.sub(r"\{[a-z_]+\}", ANY_ID, path))
        for path, item in spec["paths"].items() for method in item
        if method.upper() in ("POST", "PUT", "PATCH", "DELETE")
    ]


# --------------------------------------------------------------------------- cross-origin


@pytest.mark.parametrize("headers", [
    {"Origin": EVIL},
    {"Origin": "null"},
    {"Sec-Fetch-Site": "cross-site"},
    {"Sec-Fetch-Site": "same-site"},  # another port of localhost is the same site
    {"Origin": EVIL, "Sec-Fetch-Site": "cross-site"},
])
def test_a_cross_origin_state_change_is_refused_before_the_body_is_read(
    client: httpx.Client, headers: dict[str, str]
) -> None:
    before = client.get("/laps").json()
    # a multipart upload needs no CORS preflight: this is what any web page can send
    upload_attempt = client.post("/laps", headers=headers,
                                 files={"file": ("x.csv", b"t_s,p_ref_bar\n0,0\n1,1\n")})
    assert upload_attempt.status_code == 403, upload_attempt.text
    assert "cross-origin request refused" in upload_attempt.json()["detail"]
    for method, path in _mutating_routes(client):
        response = client.request(method, path, json={}, headers=headers)
        assert response.status_code == 403, (method, path, response.text)
    assert client.get("/laps").json() == before
    assert client.get("/sessions", headers=headers).status_code == 200  # reads stay open


def test_the_services_own_pages_and_scripts_still_change_state(
    server: ServerProcess, client: httpx.Client
) -> None:
    own = {"Origin": server.base_url, "Sec-Fetch-Site": "same-origin"}
    session = client.post("/sessions", json={"scenario": "step"}, headers=own)
    assert session.status_code == 202, session.text
    typed = client.post("/sessions", json={"scenario": "step"}, headers={"Sec-Fetch-Site": "none"})
    assert typed.status_code == 202  # no Origin, no fetch metadata: curl, httpx, scripts
    assert client.post("/sessions", json={"scenario": "step"}).status_code == 202


@pytest.fixture(scope="module")
def guarded(make_server: Callable[..., ServerProcess]) -> ServerProcess:
    return make_server(api_token=TOKEN, cors_origins="http://ok.example")


def test_the_token_or_a_configured_origin_lets_a_cross_origin_request_through(
    guarded: ServerProcess,
) -> None:
    with guarded.client() as client:  # carries the token
        crossing = client.post("/sessions", json={"scenario": "step"}, headers={"Origin": EVIL})
        assert crossing.status_code == 202, crossing.text
        allowed = client.post("/sessions", json={"scenario": "step"},
                              headers={"Origin": "http://ok.example"})
        assert allowed.status_code == 202
    with httpx.Client(base_url=guarded.base_url, timeout=30) as anonymous:
        refused = anonymous.post("/sessions", json={"scenario": "step"}, headers={"Origin": EVIL})
        assert refused.status_code == 403
        # an allowed origin still needs the token when one is set
        untokened = anonymous.post("/sessions", json={"scenario": "step"},
                                   headers={"Origin": "http://ok.example"})
        assert untokened.status_code == 401


# --------------------------------------------------------------------------- bounded 422s


def _keys_body(n: int) -> bytes:
    """A compact session body whose ``set`` has ``n`` unknown keys."""
    body = {"scenario": "step", "set": {f"{i:x}": 0 for i in range(n)}}
    return json.dumps(body, separators=(",", ":")).encode()


def test_a_body_of_110000_unknown_keys_is_refused_fast_small_and_off_the_loop(
    client: httpx.Client,
) -> None:
    body = _keys_body(110_000)
    assert 1_000_000 < len(body) <= JSON_BODY_LIMIT  # the 1 MB of the report, under 413
    answers: list[httpx.Response] = []
    elapsed_s: list[float] = []

    def post() -> None:
        with httpx.Client(base_url=client.base_url, timeout=30) as own:
            t0 = time.perf_counter()
            answers.append(own.post("/sessions", content=body,
                                    headers={"Content-Type": "application/json"}))
            elapsed_s.append(time.perf_counter() - t0)

    time.sleep(10.5)  # let the monitor's recent window forget earlier tests
    threads = [threading.Thread(target=post) for _ in range(3)]  # three at once, as reported
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(60)
    lag_ms = client.get("/health").json()["recent_max_loop_lag_ms"]
    assert [a.status_code for a in answers] == [422] * 3
    assert all(len(a.content) < 1024 for a in answers)  # was 21 MB
    assert f"more than {JSON_MAX_KEYS} keys" in answers[0].json()["message"]
    # was 8 s each and 16.9 s of loop lag; 2 shared cores: 1 s and 250 ms of margin
    assert max(elapsed_s) < 1.0, elapsed_s
    assert lag_ms < 250, lag_ms
    print(f"3 x {len(body)} B of 110,000 keys at once: 422 of {len(answers[0].content)} B in"
          f" {max(elapsed_s) * 1000:.0f} ms at most; loop lag {lag_ms:.1f} ms")


def test_a_422_lists_at_most_n_problems_then_how_many_more(client: httpx.Client) -> None:
    n = JSON_MAX_KEYS - 10  # under the key limit: every one is validated and refused
    response = client.post("/sessions", content=_keys_body(n),
                           headers={"Content-Type": "application/json"})
    assert response.status_code == 422
    document = response.json()
    assert len(document["detail"]) == MAX_PROBLEMS
    assert document["more"] == n - MAX_PROBLEMS
    assert document["message"].endswith(f"; and {n - MAX_PROBLEMS} more")
    assert document["detail"][0]["loc"] == ["body", "set", "0"]
    assert len(response.content) < 8192
    untyped = client.post("/sessions", content=_keys_body(110_000))  # no content type
    assert untyped.status_code == 422 and len(untyped.content) < 1024


@pytest.mark.parametrize("body", [
    b"[" * 300 + b"]" * 300,  # nested past the container limit
    b'{"lap_ids": [' + b",".join([b'"x"'] * 20_000) + b"]}",  # 20,000 items of 20,000 errors
])
def test_a_body_too_deep_or_too_long_is_422_in_one_line(client: httpx.Client, body: bytes) -> None:
    response = client.post("/batches", content=body, headers={"Content-Type": "application/json"})
    assert response.status_code == 422
    assert response.json()["detail"][0]["type"] == "json_too_complex"
    assert len(response.content) < 1024


# --------------------------------------------------------------------------- strict types


@pytest.mark.parametrize(("body", "loc"), [
    ({"scenario": "step", "live": "yes"}, ["body", "live"]),
    ({"scenario": "step", "live": 1}, ["body", "live"]),
    ({"scenario": "step", "set": {"plant.x_dz_mm": "2.0"}}, ["body", "set", "plant.x_dz_mm"]),
    ({"scenario": "step", "set": {"scenario.laps": "3"}}, ["body", "set", "scenario.laps"]),
])
def test_strings_are_not_coerced_to_numbers_or_booleans(
    client: httpx.Client, body: dict[str, object], loc: list[str]
) -> None:
    response = client.post("/sessions", json=body)
    assert response.status_code == 422, response.text
    assert response.json()["detail"][0]["loc"] == loc


def test_a_grid_value_must_have_the_parameters_type(
    client: httpx.Client, lap_files: list[Path]
) -> None:
    lap = upload(client, lap_files[0]).json()
    response = client.post("/batches", json={"lap_ids": [lap["id"]],
                                             "grid": {"plant.x_dz_mm": [1.0, "2.0"]}})
    assert response.status_code == 422, response.text
    assert response.json()["detail"][0]["loc"] == ["body", "grid", "plant.x_dz_mm", 1]
    whole = client.post("/batches", json={"lap_ids": [lap["id"]],
                                          "grid": {"plant.x_dz_mm": [1.0, 2]}})
    assert whole.status_code == 202  # an integer is a number


def test_the_openapi_document_says_types_are_strict(client: httpx.Client) -> None:
    spec = client.get("/openapi.json").json()
    assert "strict" in spec["info"]["description"]
    live = spec["components"]["schemas"]["SessionCreate"]["properties"]["live"]
    assert live["type"] == "boolean"


# --------------------------------------------------------------------------- resubmit race


def test_ten_concurrent_resubmits_run_the_session_once(
    server: ServerProcess, client: httpx.Client, lap_files: list[Path]
) -> None:
    lap = upload(client, lap_files[-1]).json()
    stored = server.data_dir / "laps" / f"{lap['id']}.{lap['format']}"
    kept = stored.read_bytes()
    stored.unlink()  # the session fails: its lap file is gone
    session = client.post("/sessions", json={"lap_id": lap["id"]}).json()
    assert wait_session(client, session["id"])["status"] == "failed"
    stored.write_bytes(kept)  # the rerun succeeds and takes long enough to stay queued/running
    start = threading.Barrier(10)
    codes: list[int] = []

    def resubmit() -> None:
        with httpx.Client(base_url=server.base_url, timeout=30) as own:
            start.wait(10)
            codes.append(own.post(f"/sessions/{session['id']}/resubmit").status_code)

    threads = [threading.Thread(target=resubmit) for _ in range(10)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(60)
    assert sorted(codes) == [202] + [409] * 9, codes
    done = wait_session(client, session["id"])
    assert done["status"] == "done" and done["attempts"] == 2, done


def test_ten_concurrent_stops_stop_the_live_session_once(
    server: ServerProcess, client: httpx.Client, lap_files: list[Path]
) -> None:
    lap = upload(client, lap_files[2]).json()  # 10 s replayed live
    session = client.post("/sessions", json={"lap_id": lap["id"], "live": True}).json()
    wait_until(lambda: client.get(f"/sessions/{session['id']}").json(),
               lambda s: s["status"] != "queued" and (s["progress_t_s"] or 0) > 0.2
               or s["status"] not in ("queued", "running"), timeout_s=60)
    start = threading.Barrier(10)

    def stop(_: int) -> httpx.Response:
        with httpx.Client(base_url=server.base_url, timeout=60) as own:
            start.wait(10)
            return own.post(f"/sessions/{session['id']}/stop")

    with ThreadPoolExecutor(10) as pool:
        answers = list(pool.map(stop, range(10)))
    codes = sorted(a.status_code for a in answers)
    assert codes == [200] + [409] * 9, [a.text for a in answers]
    winner = next(a.json() for a in answers if a.status_code == 200)
    assert winner["status"] == "done" and winner["stopped"], winner
    assert "already being stopped" in next(
        a.json()["detail"] for a in answers if a.status_code == 409)
    assert client.get(f"/sessions/{session['id']}").json()["attempts"] == 1


# --------------------------------------------------------------------------- storage errors


def test_sqlite_busy_and_read_only_map_to_503_naming_the_cause(tmp_path: Path) -> None:
    # real SQLite errors, not constructed ones
    path = tmp_path / "db.sqlite3"
    holder = sqlite3.connect(path, isolation_level=None)
    holder.execute("CREATE TABLE t (x)")
    holder.execute("BEGIN EXCLUSIVE")
    other = sqlite3.connect(path, timeout=0, isolation_level=None)
    with pytest.raises(sqlite3.OperationalError) as busy:
        other.execute("INSERT INTO t VALUES (1)")
    assert storage_failure(busy.value) == (
        503, "the database is busy (held by another process): try again")
    holder.execute("ROLLBACK")
    reader = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
    with pytest.raises(sqlite3.OperationalError) as read_only:
        reader.execute("INSERT INTO t VALUES (1)")
    status, line = storage_failure(read_only.value) or (0, "")
    assert status == 503 and "read-only" in line
    with pytest.raises(OSError) as missing:
        (tmp_path / "no" / "such").read_text()
    assert storage_failure(missing.value) is None  # a bug, not the disk: stays a 500


# --------------------------------------------------------------------------- [::1]


def test_bbw_serve_on_ipv6_loopback_answers(tmp_path: Path) -> None:
    data_dir = tmp_path / "data"
    port = free_port()
    argv = [PYTHON, "-m", "bbw.server.serve_cli", "--host", "::1", "--port", str(port),
            "--data-dir", str(data_dir), "--no-viewer", "--log-level", "warning"]

    class OnV6(ServerProcess):
        @property
        def base_url(self) -> str:
            return f"http://[::1]:{self.port}"

    server = OnV6(data_dir=data_dir, port=port, env=server_env(data_dir), argv=argv,
                  log_path=tmp_path / "server.log")
    try:
        server.start()
        with server.client() as client:  # Host: [::1]:port
            assert client.get("/health").status_code == 200
            own = {"Origin": server.base_url}
            session = client.post("/sessions", json={"scenario": "step"}, headers=own)
            assert session.status_code == 202
            assert client.get("/health", headers={"Host": "localhost"}).status_code == 200
            assert client.get("/health", headers={"Host": "evil.example"}).status_code == 400
    finally:
        server.stop(timeout_s=30)


# --------------------------------------------------------------------------- lap pool


def test_a_slow_lap_upload_does_not_delay_a_session(
    make_server: Callable[..., ServerProcess], tmp_path: Path
) -> None:
    # one session worker: before, the upload's check took it and the session queued behind
    server = make_server(workers=1, max_upload_mb=64)
    big = tmp_path / "long.csv"
    t_s = [k / 500 for k in range(1_500_000)]  # 3000 s at 500 Hz: ~3-9 s to read and check
    big.write_text("t_s,p_ref_bar\n" + "".join(f"{t:.3f},{(t % 7):.3f}\n" for t in t_s))
    uploaded_at: list[float] = []

    def send() -> None:
        with httpx.Client(base_url=server.base_url, timeout=120) as own:
            assert upload(own, big).status_code == 201
        uploaded_at.append(time.time())

    sender = threading.Thread(target=send)
    with server.client() as client:
        sender.start()
        time.sleep(1.0)  # the file is sent (22 MB over loopback) and being checked
        session = client.post("/sessions", json={"scenario": "step"}).json()
        done = wait_session(client, session["id"], timeout_s=120)
        sender.join(120)
    assert done["status"] == "done"
    finished_at = datetime.fromisoformat(done["finished_at"]).timestamp()
    # the session ran while the check ran, not after it (same clock: one machine); a
    # step session takes ~1 s, the check of 1.5 million samples 3-9 s
    assert uploaded_at and finished_at < uploaded_at[0], (finished_at, uploaded_at)
