"""Settings of the service: one pydantic-settings class, read from ``BBW_*`` variables.

Every field can be set from the environment (``BBW_PORT=8080``, ``BBW_API_TOKEN=...``,
``BBW_CORS_ORIGINS=http://a.example,http://b.example``) or given to
:func:`bbw.server.app.create_app` as a :class:`Settings` object (tests, ``bbw serve``).
"""

from __future__ import annotations

import os
from functools import lru_cache
from pathlib import Path
from typing import Annotated, Any

from pydantic import Field, SecretStr, field_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

__all__ = ["DB_BUSY_TIMEOUT_S", "Settings", "get_settings"]

#: How long a write waits for the database held by another process, by default [s].
DB_BUSY_TIMEOUT_S = 5.0


def _default_workers() -> int:
    return max(1, os.cpu_count() or 1)


class Settings(BaseSettings):
    """Configuration of ``bbw serve``.

    Attributes
    ----------
    host, port
        Where the API listens; 127.0.0.1 unless told otherwise.
    data_dir
        SQLite database and session files (created if missing).
    api_token
        If set, every POST/PUT/PATCH/DELETE needs ``Authorization: Bearer <token>``.
    max_upload_mb
        Largest lap file accepted by ``POST /laps`` [MiB]; larger ones get 413.
    workers
        Size of the process pool for whole sessions and of the local batch pool.
    dask_scheduler
        ``tcp://host:port`` of a Dask scheduler for batches (its workers must see
        ``data_dir`` at the same path); None runs batches on the local pool.
    viewer, viewer_grpc_port, viewer_web_port, viewer_memory_limit
        The supervised Rerun viewer (``rerun --serve-web``); a port of 0 picks a free one.
    cors_origins
        Origins allowed to call the API from a browser; none by default.
    dashboard
        Serve the dashboard at ``/``.
    live_chunk_ticks, live_pace, max_live_sessions
        Live sessions: pressure-loop ticks per chunk (10 = 50 ms), simulated seconds per
        wall-clock second (1.0 = real time), how many may run at once.
    max_session_laps
        Largest ``scenario.laps`` a session submitted to the API may run (a ``stint`` of
        20 laps is ~2000 s simulated and ~340 MB at its peak); more is a 422. The
        command line keeps the full range of the parameter.
    max_lap_s
        Longest lap file accepted (``POST /laps``, lap sessions) [s]; a longer one is
        refused while it is read (:func:`bbw.sessions.io.lever.read_lever`).
    header_timeout_s, keep_alive_s, max_connections
        HTTP limits of ``bbw serve`` (:mod:`bbw.server.protocol`): the longest wait for a
        request's headers, for the next request on an idle connection, and the most
        connections open at once (more get 503 and are closed).
    db_busy_timeout_s
        How long a write waits for the database while another process holds it [s];
        then the request is refused with 503 "the database is busy".
    """

    model_config = SettingsConfigDict(env_prefix="BBW_", extra="ignore")

    host: str = Field("127.0.0.1", description="interface to listen on")
    port: int = Field(8000, ge=0, le=65535, description="TCP port of the API (0 = any free)")
    data_dir: Path = Field(Path("data"), description="database and session files")
    api_token: SecretStr | None = Field(None, description="bearer token for mutating routes")
    max_upload_mb: float = Field(50.0, gt=0, le=4096, description="largest lap upload [MiB]")
    workers: int = Field(default_factory=_default_workers, ge=1, le=256,
                         description="worker processes for sessions and batches")
    dask_scheduler: str | None = Field(
        None, pattern=r"^tcp://[^\s/:]+:\d{1,5}$", description="Dask scheduler for batches"
    )
    viewer: bool = Field(True, description="start and supervise the Rerun web viewer")
    viewer_grpc_port: int = Field(0, ge=0, le=65535, description="viewer gRPC port (0 = free)")
    viewer_web_port: int = Field(0, ge=0, le=65535, description="viewer web port (0 = free)")
    viewer_memory_limit: str = Field("500MiB", min_length=1, description="viewer buffer")
    cors_origins: Annotated[list[str], NoDecode] = Field(
        default_factory=list, description="browser origins allowed by CORS"
    )
    dashboard: bool = Field(True, description="serve the dashboard at /")
    live_chunk_ticks: int = Field(10, ge=1, le=200, description="ticks per live chunk")
    live_pace: float = Field(1.0, gt=0, le=1000, description="simulated s per wall-clock s")
    max_live_sessions: int = Field(8, ge=1, le=64, description="live sessions at once")
    max_session_laps: int = Field(20, ge=1, le=500, description="most scenario.laps per session")
    max_lap_s: float = Field(3600.0, gt=0, le=86400, description="longest uploaded lap [s]")
    header_timeout_s: float = Field(10.0, gt=0, le=600, description="wait for headers [s]")
    keep_alive_s: float = Field(5.0, gt=0, le=600, description="idle keep-alive [s]")
    max_connections: int = Field(4096, ge=16, le=1_000_000,
                                 description="connections open at once")
    db_busy_timeout_s: float = Field(DB_BUSY_TIMEOUT_S, gt=0, le=600,
                                     description="wait for a database held elsewhere [s]")

    @field_validator("cors_origins", mode="before")
    @classmethod
    def _split_origins(cls, value: Any) -> Any:
        """Accept a comma-separated string (the environment) as well as a list."""
        if isinstance(value, str):
            value = value.strip()
            if value.startswith("["):
                import json

                return json.loads(value)
            return [item.strip() for item in value.split(",") if item.strip()]
        return value

    @property
    def max_upload_bytes(self) -> int:
        """``max_upload_mb`` in bytes."""
        return int(self.max_upload_mb * 1024 * 1024)

    def token(self) -> str | None:
        """The API token in clear, or None when the API is open."""
        token = self.api_token.get_secret_value() if self.api_token else ""
        return token or None


@lru_cache(maxsize=1)
def get_settings() -> Settings:
    """The settings from the environment, read once (``get_settings.cache_clear()``)."""
    return Settings()
