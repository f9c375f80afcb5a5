"""The database schema of the store and the helpers around it: ids, JSON columns.

Ids are ``uuid4().hex``; :func:`check_id` accepts nothing else, so an id can be used in a
file name without ever naming a path.
"""

from __future__ import annotations

import re
import uuid
from typing import Any

from bbw.server.errors import NotFoundError
from bbw.sessions.io.json_safe import dumps as json_dumps

__all__ = [
    "ID_REGEX",
    "INTERRUPTED_REASON",
    "SCHEMA",
    "SCHEMA_VERSION",
    "check_id",
    "dumps",
    "is_id",
    "new_id",
]

#: The only ids the service hands out: 32 lower-case hex digits (a JSON-schema pattern;
#: :func:`check_id` matches it against the whole string).
ID_REGEX = r"^[0-9a-f]{32}$"
_ID = re.compile(ID_REGEX)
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
CREATE TABLE IF NOT EXISTS lap_hashes (
    sha256 TEXT PRIMARY KEY, lap_id TEXT NOT NULL REFERENCES laps (id)
);
CREATE TABLE IF NOT EXISTS session_labels (
    session_id TEXT PRIMARY KEY, name TEXT,
    tags TEXT NOT NULL DEFAULT '[]', notes TEXT
);
CREATE TABLE IF NOT EXISTS parameter_defaults (name TEXT PRIMARY KEY, value TEXT NOT NULL);
"""


def new_id() -> str:
    """A fresh id (32 hex digits)."""
    return uuid.uuid4().hex


def is_id(value: object) -> bool:
    """True if ``value`` is an id this service could have handed out."""
    return isinstance(value, str) and _ID.fullmatch(value) is not None


def check_id(kind: str, item_id: str) -> str:
    """``item_id`` if it is one of ours, else :class:`NotFoundError` (never a path)."""
    if not is_id(item_id):
        raise NotFoundError(kind, str(item_id))
    return item_id


def dumps(value: Any) -> str | None:
    """Compact strict JSON of a column value (NaN -> null; None stays NULL)."""
    return None if value is None else json_dumps(value, compact=True)
