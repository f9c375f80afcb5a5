"""The database schema of the store and the helpers around it: ids, JSON columns.

Ids are ``uuid4().hex``; :func:`check_id` accepts nothing else, so an id can be used in a
file name without ever naming a path.
"""

from __future__ import annotations

import json
import re
import sqlite3
import uuid
from typing import Any

from bbw.server.errors import NotFoundError

__all__ = [
    "ACTIVE_STATUSES",
    "ID_PATTERN",
    "INTERRUPTED_REASON",
    "SCHEMA",
    "SCHEMA_VERSION",
    "check_id",
    "dumps",
    "new_id",
    "row_dict",
]

#: The only ids the service hands out: 32 lower-case hex digits.
ID_PATTERN = re.compile(r"^[0-9a-f]{32}\Z")
#: Statuses of work that has not ended.
ACTIVE_STATUSES = ("queued", "running")
#: Why work left active by a previous server process is marked ``interrupted``.
INTERRUPTED_REASON = "server stopped while running"

SCHEMA_VERSION = 1
SCHEMA = """
CREATE TABLE IF NOT EXISTS sessions (
    id TEXT PRIMARY KEY, created_at REAL NOT NULL, started_at REAL, finished_at REAL,
    status TEXT NOT NULL, scenario TEXT, lap_id TEXT, live INTEGER NOT NULL,
    request_set TEXT NOT NULL, overrides TEXT NOT NULL, progress_t_s REAL,
    duration_s REAL, kpis TEXT, events TEXT, parameter_changes TEXT, error TEXT,
    stopped INTEGER NOT NULL DEFAULT 0, viewer TEXT, attempts INTEGER NOT NULL DEFAULT 1
);
CREATE INDEX IF NOT EXISTS sessions_created ON sessions (created_at);
CREATE INDEX IF NOT EXISTS sessions_status ON sessions (status);
CREATE TABLE IF NOT EXISTS laps (
    id TEXT PRIMARY KEY, created_at REAL NOT NULL, filename TEXT NOT NULL,
    format TEXT NOT NULL, size_bytes INTEGER NOT NULL, samples INTEGER NOT NULL,
    duration_s REAL NOT NULL, rate_hz REAL NOT NULL, metadata TEXT NOT NULL,
    has_measured INTEGER NOT NULL
);
CREATE TABLE IF NOT EXISTS batches (
    id TEXT PRIMARY KEY, created_at REAL NOT NULL, started_at REAL, finished_at REAL,
    status TEXT NOT NULL, lap_ids TEXT NOT NULL, request_set TEXT NOT NULL,
    overrides TEXT NOT NULL, grid TEXT NOT NULL, total INTEGER NOT NULL, error TEXT
);
CREATE TABLE IF NOT EXISTS batch_runs (
    batch_id TEXT NOT NULL REFERENCES batches (id), idx INTEGER NOT NULL,
    lap_id TEXT NOT NULL, grid_point TEXT NOT NULL, status TEXT NOT NULL,
    kpis TEXT, events TEXT, error TEXT, finished_at REAL,
    PRIMARY KEY (batch_id, idx)
);
CREATE TABLE IF NOT EXISTS parameter_defaults (name TEXT PRIMARY KEY, value TEXT NOT NULL);
"""
_JSON_FIELDS = {
    "request_set", "overrides", "kpis", "events", "parameter_changes", "viewer", "metadata",
    "lap_ids", "grid", "grid_point",
}
_BOOL_FIELDS = {"live", "stopped", "has_measured"}


def new_id() -> str:
    """A fresh id (32 hex digits)."""
    return uuid.uuid4().hex


def check_id(kind: str, item_id: str) -> str:
    """``item_id`` if it is one of ours, else :class:`NotFoundError` (never a path)."""
    if not isinstance(item_id, str) or not ID_PATTERN.match(item_id):
        raise NotFoundError(kind, str(item_id))
    return item_id


def dumps(value: Any) -> str | None:
    """Strict, compact JSON of a column value (None stays NULL)."""
    return None if value is None else json.dumps(value, allow_nan=False, separators=(",", ":"))


def row_dict(row: sqlite3.Row | None) -> dict[str, Any] | None:
    """A row as a dict with its JSON columns decoded and its flags as booleans."""
    if row is None:
        return None
    out = dict(row)
    for key, value in out.items():
        if key in _JSON_FIELDS and value is not None:
            out[key] = json.loads(value)
        elif key in _BOOL_FIELDS and value is not None:
            out[key] = bool(value)
    return out
