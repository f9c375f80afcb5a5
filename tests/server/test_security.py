"""Security: loopback by default, the bearer token on every mutating route, CORS closed
unless configured, trusted Host names, and ids that never become paths."""

from __future__ import annotations

import re
from collections.abc import Callable
from pathlib import Path

import httpx
import psutil
import pytest
from server_harness import ServerProcess, stopped_cleanly, upload, wait_session, wait_until

TOKEN = "s3cret-token"
ANY_ID = "0" * 32


@pytest.fixture(scope="module")
def guarded(make_server: Callable[..., ServerProcess]) -> ServerProcess:
    """A server with an API token and one allowed CORS origin."""
    return make_server(api_token=TOKEN, cors_origins="http://ok.example")


def _listening(pid: int) -> list[tuple[str, int]]:
    process = psutil.Process(pid)
    return [
        (c.laddr.ip, c.laddr.port) for c in process.net_connections(kind="inet")
        if c.status == psutil.CONN_LISTEN
    ]


def test_bbw_serve_binds_loopback_by_default(make_server: Callable[..., ServerProcess]) -> None:
    # python -m bbw.server.serve_cli without --host; --demo submits a session and prints URLs
    server = make_server(cli=True, cli_args=("--demo",))
    assert server.proc is not None
    sockets = _listening(server.proc.pid)
    assert ("127.0.0.1", server.port) in sockets
    assert {ip for ip, _ in sockets} == {"127.0.0.1"}
    for pid in server.remember_children():  # workers listen on nothing
        if psutil.pid_exists(pid):
            assert _listening(pid) == []
    with server.client() as client:
        demo = wait_until(lambda: client.get("/sessions").json(), bool, timeout_s=30)
        assert demo[0]["scenario"] == "lap" and not demo[0]["live"]  # no viewer: whole
        assert wait_session(client, demo[0]["id"])["status"] == "done"
    assert f"dashboard:  {server.base_url}/" in server.log()
    assert f"session:    {server.base_url}/sessions/{demo[0]['id']}" in server.log()
    assert stopped_cleanly(server.stop())


def _mutating_routes(client: httpx.Client) -> list[tuple[str, str]]:
    spec = client.get("/openapi.json").json()
    routes = []
    for path, item in spec["paths"].items():
        for method in item:
            if method.upper() in ("POST", "PUT", "PATCH", "DELETE"):
                routes.append((method.upper(), re.sub(r"\{[a-z_]+\}", ANY_ID, path)))
    return routes


def test_every_mutating_route_needs_the_token(guarded: ServerProcess) -> None:
    with httpx.Client(base_url=guarded.base_url, timeout=30) as anonymous:
        routes = _mutating_routes(anonymous)
        assert ("POST", "/sessions") in routes and ("PATCH", "/parameters") in routes
        assert ("POST", "/laps") in routes and ("PUT", "/parameters") in routes
        for method, path in routes:
            for headers in ({}, {"Authorization": "Bearer wrong"}, {"Authorization": TOKEN}):
                response = anonymous.request(method, path, json={}, headers=headers)
                assert response.status_code == 401, (method, path, headers)
                assert response.headers["www-authenticate"] == "Bearer"
        upload_attempt = anonymous.post("/laps", files={"file": ("x.csv", b"t_s,p_ref_bar\n")})
        assert upload_attempt.status_code == 401
        for path in ("/health", "/sessions", "/laps", "/batches", "/parameters", "/scenarios"):
            assert anonymous.get(path).status_code == 200, path
        assert anonymous.get("/laps").json() == []  # nothing got in
    with guarded.client() as client:
        session = client.post("/sessions", json={"scenario": "step"})
        assert session.status_code == 202
        assert wait_session(client, session.json()["id"])["status"] == "done"


def test_cors_is_closed_by_default(client: httpx.Client) -> None:
    origin = {"Origin": "http://evil.example"}
    assert "access-control-allow-origin" not in client.get("/sessions", headers=origin).headers
    preflight = client.options("/sessions", headers={
        **origin, "Access-Control-Request-Method": "POST"})
    assert "access-control-allow-origin" not in preflight.headers
    assert preflight.status_code >= 400


def test_cors_allows_only_the_configured_origins(guarded: ServerProcess) -> None:
    with guarded.client() as client:
        ok = client.get("/sessions", headers={"Origin": "http://ok.example"})
        assert ok.headers["access-control-allow-origin"] == "http://ok.example"
        evil = client.get("/sessions", headers={"Origin": "http://evil.example"})
        assert "access-control-allow-origin" not in evil.headers
        preflight = client.options("/sessions", headers={
            "Origin": "http://ok.example", "Access-Control-Request-Method": "POST",
            "Access-Control-Request-Headers": "authorization,content-type"})
        assert preflight.status_code == 200
        assert preflight.headers["access-control-allow-origin"] == "http://ok.example"


def test_foreign_host_names_are_refused(client: httpx.Client) -> None:
    assert client.get("/health", headers={"Host": "evil.example"}).status_code == 400
    assert client.get("/health", headers={"Host": "localhost:1"}).status_code == 200


def test_ids_are_generated_never_paths(
    server: ServerProcess, client: httpx.Client, tmp_path: Path
) -> None:
    target = server.data_dir.parent / "escaped.csv"
    own = tmp_path / "own.csv"  # content no other test uploads (the same content is stored once)
    own.write_text("t_s,p_ref_bar\n" + "".join(f"{k * 0.01:.2f},{k % 70 * 0.3:.1f}\n"
                                               for k in range(400)))
    lap = upload(client, own, name="../../../escaped.csv").json()
    assert re.fullmatch(r"[0-9a-f]{32}", lap["id"])
    assert lap["filename"] == "escaped.csv"
    assert not target.exists()
    assert (server.data_dir / "laps" / f"{lap['id']}.csv").is_file()
    for bad in ("%2E%2E", "..%2F..%2Fbbw.sqlite3", "%2Fetc%2Fpasswd", ANY_ID.upper()):
        assert client.get(f"/laps/{bad}").status_code == 404
        assert client.get(f"/sessions/{bad}/telemetry.csv").status_code == 404
