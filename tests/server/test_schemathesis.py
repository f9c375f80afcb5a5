"""schemathesis over our own OpenAPI, against a real uvicorn server over HTTP.

The schema is the one the running server publishes at ``/openapi.json`` (loaded with
``schemathesis.openapi.from_dict``); every operation in it gets generated requests that
fit the schema (positive) and that break it (negative), sent over real HTTP
(``requests``, through :meth:`schemathesis.Case.call`) to a uvicorn server started by
``make_server``, never in process. Every answer is checked with schemathesis' own
checks: no 5xx (``not_a_server_error``), a documented status code, a documented content
type, a body that fits the documented schema, and a 4xx for every request that breaks
the schema (``negative_data_rejection``). The failures of the whole run are collected
and reported together, one per operation, check and status.

Path ids are generated too (any string: a 404), and cases of an operation with ids are
also drawn on the ids of a finished session, an uploaded lap and a finished batch, so
that the 200 and 409 answers are checked as well.

The server runs with small limits so that the generated work stays small and ends: one
worker, one live session at a time at 50× real time, ``scenario.laps`` at most 2
(``BBW_MAX_SESSION_LAPS``). Each request has a 20 s timeout; a slower answer fails the
test at once as a transport error.
"""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import hypothesis
import numpy as np
import pytest
import requests
import schemathesis
from hypothesis import HealthCheck, Phase, given
from hypothesis import strategies as st
from hypothesis.errors import Unsatisfiable
from schemathesis import GenerationMode
from schemathesis.checks import not_a_server_error
from schemathesis.errors import FailureGroup
from schemathesis.schemas import APIOperation
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    negative_data_rejection,
    response_schema_conformance,
    status_code_conformance,
)
from server_harness import ServerProcess, upload, wait_batch, wait_session

from bbw.sessions.io.lever import write_lever_csv

#: long-running: `make test-slow` (and CI) runs it, not the quick `make test`
pytestmark = pytest.mark.slow

#: Settings of the fuzzed server: whatever is generated stays small and ends.
SERVER_SETTINGS: dict[str, Any] = {
    "max_upload_mb": 1, "workers": 1, "max_live_sessions": 1, "live_pace": 50,
    "live_chunk_ticks": 20, "max_session_laps": 2,
}
#: Generated cases per operation and generation mode (hypothesis may stop earlier when an
#: operation has few distinct requests: ``GET /health`` has one).
EXAMPLES_PER_MODE = 50
#: The requests the run must actually send: enough to be a fuzz test, not a smoke test.
MIN_REQUESTS = 1000
#: Longest answer accepted [s]; a slower one means a request started unbounded work.
REQUEST_TIMEOUT_S = 20.0
CHECKS = [
    not_a_server_error, status_code_conformance, content_type_conformance,
    response_schema_conformance, negative_data_rejection,
]


@dataclass
class FuzzLog:
    """What the run sent and what failed, by operation."""

    requests: int = 0
    by_operation: dict[str, Counter[int]] = field(default_factory=dict)  # label -> statuses
    failures: dict[str, str] = field(default_factory=dict)  # title -> first report
    not_negatable: list[str] = field(default_factory=list)  # no invalid request exists

    def sent(self, label: str, status_code: int) -> None:
        self.requests += 1
        self.by_operation.setdefault(label, Counter())[status_code] += 1


@pytest.fixture(scope="module")
def fuzzed_server(make_server: Callable[..., ServerProcess]) -> ServerProcess:
    return make_server(**SERVER_SETTINGS)


@pytest.fixture(scope="module")
def known_ids(fuzzed_server: ServerProcess, tmp_path_factory: pytest.TempPathFactory
              ) -> dict[str, str]:
    """Ids of a done session, an uploaded lap and a done batch, by path parameter name."""
    lap_path = tmp_path_factory.mktemp("fuzz") / "lap.csv"
    t_s = np.arange(400) / 200.0
    write_lever_csv(lap_path, t_s, 10.0 * np.sin(np.pi * t_s / t_s[-1]) ** 2)
    with fuzzed_server.client() as client:
        lap = upload(client, lap_path).raise_for_status().json()
        session = client.post("/sessions", json={"scenario": "step"}).raise_for_status().json()
        batch = client.post("/batches", json={"lap_ids": [lap["id"]]}).raise_for_status().json()
        assert wait_session(client, session["id"])["status"] == "done"
        assert wait_batch(client, batch["id"])["status"] == "done"
    return {"session_id": session["id"], "lap_id": lap["id"], "batch_id": batch["id"]}


def _strategy(operation: APIOperation, mode: GenerationMode,
              known: dict[str, str]) -> st.SearchStrategy[schemathesis.Case]:
    """Generated cases, and cases on the ids of :func:`known_ids` for the path ids."""
    generated = operation.as_strategy(generation_mode=mode)
    ids = {p.name: known[p.name] for p in operation.path_parameters if p.name in known}
    if not ids:
        return generated
    return st.one_of(generated, operation.as_strategy(generation_mode=mode, path_parameters=ids))


def _fuzz(operation: APIOperation, mode: GenerationMode, base_url: str,
          known: dict[str, str], http: requests.Session, log: FuzzLog) -> None:
    """Send up to :data:`EXAMPLES_PER_MODE` cases of ``operation``; log every answer."""

    @hypothesis.settings(
        max_examples=EXAMPLES_PER_MODE, deadline=None, database=None, derandomize=True,
        phases=[Phase.generate],
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much,
                               HealthCheck.data_too_large],
    )
    @given(case=_strategy(operation, mode, known))
    def run(case: schemathesis.Case) -> None:
        response = case.call(base_url=base_url, session=http, timeout=REQUEST_TIMEOUT_S)
        log.sent(operation.label, response.status_code)
        try:
            case.validate_response(response, checks=CHECKS)
        except FailureGroup as group:
            for failure in group.exceptions:
                key = f"{operation.label} [{mode}] {failure.code} {response.status_code}"
                log.failures.setdefault(key, f"{key}\n{str(group)[:3000]}")

    try:
        run()
    except Unsatisfiable:
        if mode is GenerationMode.POSITIVE:
            raise
        log.not_negatable.append(operation.label)  # e.g. a path id: any string is valid


def test_every_operation_answers_as_documented(
    fuzzed_server: ServerProcess, known_ids: dict[str, str]
) -> None:
    base_url = fuzzed_server.base_url
    document = requests.get(f"{base_url}/openapi.json", timeout=10).json()
    schema = schemathesis.openapi.from_dict(document)
    operations = [result.ok() for result in schema.get_all_operations()]
    log = FuzzLog()
    started = time.monotonic()
    with requests.Session() as http:
        for operation in operations:
            for mode in (GenerationMode.POSITIVE, GenerationMode.NEGATIVE):
                _fuzz(operation, mode, base_url, known_ids, http, log)
    print(f"{log.requests} requests in {time.monotonic() - started:.1f} s")
    for label, statuses in log.by_operation.items():
        print(f"  {label}: {dict(sorted(statuses.items()))}")

    assert not log.failures, "\n\n".join(log.failures.values())
    assert log.requests >= MIN_REQUESTS, "too few requests to call this a fuzz run"
    assert set(log.by_operation) == {op.label for op in operations}, "every operation is sent"
    # A request can break the schema only where it has a constraint: operations with a
    # query or a body always have one (a path id is any string).
    constrained = {op.label for op in operations if list(op.query) or op.body}
    assert not constrained & set(log.not_negatable), log.not_negatable
    # Generated work was accepted, and refused past the limits, so both were exercised.
    sessions = log.by_operation["POST /sessions"]
    assert sessions[202] > 0 and sessions[422] > 0, sessions
    with fuzzed_server.client() as client:
        accepted = client.get("/sessions", params={"limit": 1000}).raise_for_status().json()
    laps = [s["overrides"].get("scenario.laps", 1) for s in accepted]
    assert max(laps) <= SERVER_SETTINGS["max_session_laps"], "no session runs past the limit"
