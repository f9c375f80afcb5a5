"""Bad input, one test each: a 4xx that names the field, nothing written, still serving.

The shared server has a 1 MiB upload limit. After every rejected request the data
directory holds no new lap file, ``tmp/`` is empty and ``/health`` answers.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from server_harness import ServerProcess, still_serving, upload, wait_session

NO_SUCH_ID = "0" * 32


@pytest.fixture()
def unchanged(server: ServerProcess, client: httpx.Client) -> Iterator[None]:
    """Nothing is stored by the test: same laps, same sessions, empty tmp/, still serving."""
    laps = sorted(p.name for p in (server.data_dir / "laps").iterdir())
    listed_laps = len(client.get("/laps", params={"limit": 1000}).json())
    listed_sessions = len(client.get("/sessions", params={"limit": 1000}).json())
    yield
    assert sorted(p.name for p in (server.data_dir / "laps").iterdir()) == laps
    assert list((server.data_dir / "tmp").iterdir()) == []
    assert len(client.get("/laps", params={"limit": 1000}).json()) == listed_laps
    assert len(client.get("/sessions", params={"limit": 1000}).json()) == listed_sessions
    still_serving(client)


def _unprocessable(response: httpx.Response, *loc: Any) -> dict[str, Any]:
    assert response.status_code == 422, response.text
    body = response.json()
    assert [list(d["loc"]) for d in body["detail"]][0] == list(loc), body
    return body


@pytest.mark.parametrize(
    ("value", "words"),
    [(99, "less than or equal to 10"), (-1, "greater than or equal to 0"),
     ("wide", "valid number"), (True, "boolean is not a number")],
)
def test_out_of_range_or_mistyped_parameter_is_422_naming_it(
    client: httpx.Client, unchanged: None, value: Any, words: str
) -> None:
    response = client.post("/sessions", json={"scenario": "step",
                                              "set": {"plant.x_dz_mm": value}})
    body = _unprocessable(response, "body", "set", "plant.x_dz_mm")
    assert words in body["detail"][0]["msg"]
    assert body["message"].startswith("set.plant.x_dz_mm:")


def test_unknown_parameter_is_422_naming_it(client: httpx.Client, unchanged: None) -> None:
    response = client.post("/sessions", json={"scenario": "step", "set": {"plant.bogus": 1}})
    body = _unprocessable(response, "body", "set", "plant.bogus")
    assert "unknown parameter" in body["message"]


@pytest.mark.parametrize("literal", ["NaN", "Infinity", "-Infinity"])
def test_non_finite_parameter_is_422_naming_it(
    client: httpx.Client, unchanged: None, literal: str
) -> None:
    raw = '{"scenario": "step", "set": {"estimator.forgetting": LITERAL}}'.replace(
        "LITERAL", literal)
    response = client.post("/sessions", content=raw,
                           headers={"Content-Type": "application/json"})
    body = _unprocessable(response, "body", "set", "estimator.forgetting")
    assert "finite" in body["detail"][0]["msg"]
    json.loads(response.text)  # the echoed input is strict JSON


def test_inconsistent_parameters_are_422_naming_one(client: httpx.Client,
                                                    unchanged: None) -> None:
    response = client.post("/sessions", json={
        "scenario": "step", "set": {"estimator.a_min_bar_per_mm2": 30.0}})
    body = _unprocessable(response, "body", "set", "estimator.a_min_bar_per_mm2")
    assert "estimator.a_max_bar_per_mm2" in body["message"]


def test_bad_choice_scenario_and_source_are_422(client: httpx.Client, unchanged: None) -> None:
    _unprocessable(client.post("/sessions", json={
        "scenario": "step", "set": {"controller.preset": "fast"}}),
        "body", "set", "controller.preset")
    _unprocessable(client.post("/sessions", json={"scenario": "warp"}), "body", "scenario")
    both = client.post("/sessions", json={"scenario": "step", "lap_id": NO_SUCH_ID})
    assert "exactly one of scenario and lap_id" in both.json()["message"]
    _unprocessable(client.post("/sessions", json={"lap_id": NO_SUCH_ID}), "body", "lap_id")
    _unprocessable(client.post("/sessions", json={"lap_id": "../../etc/passwd"}),
                   "body", "lap_id")
    _unprocessable(client.post("/sessions", json={"scenario": "step", "colour": "red"}),
                   "body", "colour")
    broken = client.post("/sessions", content=b'{"scenario": ',
                         headers={"Content-Type": "application/json"})
    assert broken.status_code == 422


def test_bad_parameter_defaults_are_rejected_and_kept(client: httpx.Client) -> None:
    before = client.get("/parameters").json()["overrides"]
    _unprocessable(client.put("/parameters", json={"set": {"plant.x_dz_mm": 11}}),
                   "body", "set", "plant.x_dz_mm")
    _unprocessable(client.patch("/parameters", json={"set": {"scenario.laps": 0}}),
                   "body", "set", "scenario.laps")
    assert client.get("/parameters").json()["overrides"] == before
    still_serving(client)


def test_corrupt_mcap_upload_is_422_with_the_reason(
    client: httpx.Client, unchanged: None, lap_files: list[Path]
) -> None:
    raw = bytearray(lap_files[0].read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    response = client.post("/laps", files={"file": ("corrupt.mcap", bytes(raw))})
    body = _unprocessable(response, "body", "file")
    assert "corrupt" in body["detail"][0]["msg"]
    assert "byte" in body["detail"][0]["msg"]


def test_truncated_mcap_upload_is_422_with_the_reason(
    client: httpx.Client, unchanged: None, lap_files: list[Path]
) -> None:
    raw = lap_files[0].read_bytes()
    response = client.post("/laps", files={"file": ("cut.mcap", raw[: len(raw) * 2 // 3])})
    body = _unprocessable(response, "body", "file")
    assert "truncated" in body["detail"][0]["msg"]


@pytest.mark.parametrize(
    ("content", "words"),
    [(b"", "empty"), (b"time,pressure\n0,1\n", "header"),
     (b"t_s,p_ref_bar\n0,1\n0.1,1\n", "below 50 Hz"), (b"\x89MCAP0\r\n\x00", "truncated")],
)
def test_invalid_lap_files_are_422_with_the_reason(
    client: httpx.Client, unchanged: None, content: bytes, words: str
) -> None:
    body = _unprocessable(client.post("/laps", files={"file": ("x.csv", content)}),
                          "body", "file")
    assert words in body["detail"][0]["msg"]


def test_upload_without_a_file_is_422(client: httpx.Client, unchanged: None) -> None:
    _unprocessable(client.post("/laps", data={"other": "x"}), "body", "file")


def test_upload_over_the_limit_is_413(
    client: httpx.Client, unchanged: None, lap_files: list[Path]
) -> None:
    big = lap_files[-1].read_bytes() * 20  # a valid CSV start, ~1.5 MiB > 1 MiB
    assert len(big) > 1024 * 1024
    response = client.post("/laps", files={"file": ("big.csv", big)})
    assert response.status_code == 413
    assert "upload limit of 1 MiB" in response.json()["detail"]


def test_streamed_upload_over_the_limit_is_413(client: httpx.Client, unchanged: None) -> None:
    boundary = "bbwboundary"
    head = (f"--{boundary}\r\nContent-Disposition: form-data; name=\"file\"; "
            "filename=\"big.csv\"\r\n\r\nt_s,p_ref_bar\n").encode()

    def chunks() -> Iterator[bytes]:  # no Content-Length: chunked transfer
        yield head
        for _ in range(40):
            yield b"0.001,1.0\n" * 5000
        yield f"\r\n--{boundary}--\r\n".encode()

    response = client.post("/laps", content=chunks(),
                           headers={"Content-Type": f"multipart/form-data; boundary={boundary}"})
    assert response.status_code == 413


def test_json_body_over_the_limit_is_413(client: httpx.Client, unchanged: None) -> None:
    response = client.post("/sessions", content=b'{"scenario": "' + b"x" * (2 << 20) + b'"}',
                           headers={"Content-Type": "application/json"})
    assert response.status_code == 413


@pytest.mark.parametrize(
    "path",
    [f"/sessions/{NO_SUCH_ID}", f"/sessions/{NO_SUCH_ID}/telemetry.mcap",
     f"/sessions/{NO_SUCH_ID}/telemetry.csv", f"/sessions/{NO_SUCH_ID}/recording.rrd",
     f"/laps/{NO_SUCH_ID}", f"/batches/{NO_SUCH_ID}",
     f"/batches/{NO_SUCH_ID}/runs/0/telemetry.mcap", "/sessions/not-an-id",
     "/sessions/..%2F..%2Fbbw.sqlite3/telemetry.mcap", "/laps/%2e%2e", "/nowhere"],
)
def test_unknown_id_is_404(client: httpx.Client, path: str) -> None:
    response = client.get(path)
    assert response.status_code == 404, response.text
    assert "sqlite" not in response.text.lower() or "no session" in response.text
    still_serving(client)


def test_unknown_id_on_mutating_routes_is_404(client: httpx.Client) -> None:
    for method, path, body in [
        ("PATCH", f"/sessions/{NO_SUCH_ID}/parameters", {"set": {"plant.x_dz_mm": 2.1}}),
        ("POST", f"/sessions/{NO_SUCH_ID}/stop", None),
        ("POST", f"/sessions/{NO_SUCH_ID}/resubmit", None),
        ("POST", f"/batches/{NO_SUCH_ID}/resubmit", None),
    ]:
        assert client.request(method, path, json=body).status_code == 404, path
    still_serving(client)


def test_wrong_state_is_409(client: httpx.Client) -> None:
    session = client.post("/sessions", json={"scenario": "step"}).json()
    done = wait_session(client, session["id"])
    assert done["status"] == "done"
    patch = client.patch(f"/sessions/{session['id']}/parameters",
                         json={"set": {"plant.current_limit_a": 5.0}})
    assert patch.status_code == 409 and "only live sessions" in patch.json()["detail"]
    assert client.post(f"/sessions/{session['id']}/stop").status_code == 409
    assert client.post(f"/sessions/{session['id']}/resubmit").status_code == 409
    empty = client.patch(f"/sessions/{session['id']}/parameters", json={"set": {}})
    assert empty.status_code == 422
    still_serving(client)


def test_patch_to_a_finished_live_session_is_409(client: httpx.Client) -> None:
    session = client.post("/sessions", json={"scenario": "step", "live": True}).json()
    client.post(f"/sessions/{session['id']}/stop")
    done = wait_session(client, session["id"])
    assert done["status"] == "done" and done["stopped"]
    patch = client.patch(f"/sessions/{session['id']}/parameters",
                         json={"set": {"plant.current_limit_a": 5.0}})
    assert patch.status_code == 409 and "done" in patch.json()["detail"]
    still_serving(client)


def test_bad_batches_are_422_naming_the_field(
    client: httpx.Client, lap_files: list[Path]
) -> None:
    lap_id = upload(client, lap_files[1]).json()["id"]
    before = len(client.get("/batches").json())
    cases = [
        ({"lap_ids": [NO_SUCH_ID]}, ["body", "lap_ids", 0]),
        ({"lap_ids": [lap_id, lap_id]}, ["body", "lap_ids", 1]),
        ({"lap_ids": []}, ["body", "lap_ids"]),
        ({"lap_ids": [lap_id], "grid": {"plant.x_dz_mm": [2.0, 12.0]}},
         ["body", "grid", "plant.x_dz_mm", 1]),
        ({"lap_ids": [lap_id], "grid": {"plant.nope": [1.0]}}, ["body", "grid", "plant.nope", 0]),
        ({"lap_ids": [lap_id], "grid": {"plant.x_dz_mm": []}}, ["body", "grid", "plant.x_dz_mm"]),
        ({"lap_ids": [lap_id], "set": {"plant.x_dz_mm": "NaN"}}, ["body", "set", "plant.x_dz_mm"]),
    ]
    for body, loc in cases:
        response = client.post("/batches", json=body)
        assert response.status_code == 422, (body, response.text)
        assert response.json()["detail"][0]["loc"] == loc, (body, response.text)
    assert len(client.get("/batches").json()) == before
    still_serving(client)


def test_no_bad_request_is_a_server_error(client: httpx.Client) -> None:
    probes = [
        ("POST", "/sessions", {"scenario": None}), ("POST", "/sessions", []),
        ("POST", "/sessions", {"scenario": "step", "set": []}),
        ("POST", "/sessions", b'{"scenario": "step", "set": {"scenario.laps": 1e400}}'),
        ("POST", "/sessions", b'{"scenario": "step", "set": {"scenario.seed": 1e30}}'),
        ("POST", "/batches", {"lap_ids": "x"}), ("PUT", "/parameters", {"set": None}),
        ("GET", "/sessions?limit=0", None), ("GET", "/sessions?status=lost", None),
        ("GET", "/sessions?offset=-1", None), ("DELETE", "/sessions", None),
    ]
    for method, path, body in probes:
        if isinstance(body, bytes):
            response = client.request(method, path, content=body,
                                      headers={"Content-Type": "application/json"})
        else:
            response = client.request(method, path, json=body)
        assert 400 <= response.status_code < 500, (method, path, response.text)
    still_serving(client)


# --- found by tests/server/test_schemathesis.py -----------------------------------------


def test_more_laps_than_a_session_may_run_is_422_naming_it(
    client: httpx.Client, unchanged: None
) -> None:
    # scenario.laps goes to 500 in core; a 500-lap stint is ~50,000 s simulated and
    # gigabytes of telemetry, so the API stops at BBW_MAX_SESSION_LAPS (default 20).
    before = client.get("/parameters").json()["overrides"]
    for method, path, body in [
        ("POST", "/sessions", {"scenario": "stint", "set": {"scenario.laps": 21}}),
        ("POST", "/sessions", {"scenario": "stint", "set": {"scenario.laps": 500}, "live": True}),
        ("PUT", "/parameters", {"set": {"scenario.laps": 21}}),
        ("PATCH", "/parameters", {"set": {"scenario.laps": 500}}),
    ]:
        reply = _unprocessable(client.request(method, path, json=body),
                               "body", "set", "scenario.laps")
        assert "BBW_MAX_SESSION_LAPS=20" in reply["message"], reply
    parameters = client.get("/parameters").json()
    assert parameters["overrides"] == before
    (laps,) = [row for row in parameters["parameters"] if row["name"] == "scenario.laps"]
    assert laps["max"] == 20, "the rows show the bound this server enforces"


def test_offset_past_any_list_is_422(client: httpx.Client) -> None:
    # SQLite takes 64-bit integers only: a larger offset was a 500
    for path in ("/sessions", "/laps", "/batches"):
        _unprocessable(client.get(path, params={"offset": 2**70}), "query", "offset")
    still_serving(client)


@pytest.mark.parametrize(
    ("content_type", "content"),
    [("application/json", b"\xff\xfe{"),
     ("multipart/form-data", b"no boundary")],
)
def test_body_that_cannot_be_parsed_is_422(
    client: httpx.Client, unchanged: None, content_type: str, content: bytes
) -> None:
    # FastAPI and Starlette answered 400, undocumented, for a body they cannot parse
    path = "/laps" if content_type.startswith("multipart") else "/sessions"
    response = client.post(path, content=content, headers={"Content-Type": content_type})
    body = _unprocessable(response, "body")
    assert "cannot be parsed" in body["message"], body


def test_grid_of_too_many_points_is_refused_before_it_is_expanded(
    client: httpx.Client, lap_files: list[Path]
) -> None:
    # 100 values of 8 parameters: 1e16 grid points, which the route used to list first
    lap_id = upload(client, lap_files[1]).json()["id"]
    names = ["plant.x_dz_mm", "controller.model.x_dz_mm", "plant.spring_n_per_m",
             "plant.damping_n_s_per_m", "controller.model.spring_n_per_m",
             "controller.model.damping_n_s_per_m", "plant.pressure_noise_bar",
             "controller.lead_max_bar"]
    grid = {name: [k / 100 for k in range(100)] for name in names}
    response = client.post("/batches", json={"lap_ids": [lap_id], "grid": grid}, timeout=10.0)
    body = _unprocessable(response, "body", "grid")
    assert "10000000000000000 grid points is more than 10000 runs" in body["message"]
    laps = client.post("/batches", json={"lap_ids": [lap_id],
                                         "grid": {"scenario.laps": [1, 21]}})
    assert "BBW_MAX_SESSION_LAPS" in _unprocessable(
        laps, "body", "grid", "scenario.laps", 1)["message"]
    # strict types: 21.0 is not an integer (it used to be coerced to 21)
    real = client.post("/batches", json={"lap_ids": [lap_id],
                                         "grid": {"scenario.laps": [1, 21.0]}})
    assert "valid integer" in _unprocessable(real, "body", "grid", "scenario.laps", 1)["message"]
