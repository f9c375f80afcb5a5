"""``/laps``: upload a lever reference (MCAP or CSV), list, show, delete.

An upload is streamed to ``tmp/`` as it arrives (:mod:`bbw.server.upload`: hashed on the
way, the size limit checked as it comes), read and checked in a worker process
(:func:`bbw.sessions.io.lever.read_lever`: CRCs, truncation, samples), and only then moved to
``laps/<id>.<format>`` and recorded. A logger's channel table uploaded with a channel map
(``channel`` fields, ``unit`` overrides) is read with that map in the worker and stored
converted, as a lever MCAP in bbw's units. A rejected file leaves nothing behind: 413 over
the size limit, 422 with the reason for a corrupt, truncated or invalid file or a bad map.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from fastapi import APIRouter, Request, Response
from starlette.concurrency import run_in_threadpool

from bbw.server.deps import State
from bbw.server.errors import InvalidInputError
from bbw.server.records import LapRow
from bbw.server.schemas import LapPublic, LapSource, Limit, Offset, error_responses, rounded
from bbw.server.store import check_id, new_id
from bbw.server.upload import Upload, receive_upload
from bbw.server.worker import LapRejected, TableImport
from bbw.sessions.io.channel_table import CHANNELS, parse_channel_map, parse_unit_map

__all__ = ["UPLOAD_FORM", "lap_public", "lap_source", "router"]

router = APIRouter(prefix="/laps", tags=["laps"], responses=error_responses(422, 503))
_UNSAFE = re.compile(r"[\x00-\x1f\x7f/\\]")
#: The form of ``POST /laps`` (its OpenAPI request body; the route reads it as a stream).
UPLOAD_FORM: dict[str, Any] = {
    "type": "object",
    "required": ["file"],
    "properties": {
        "file": {"type": "string", "format": "binary", "description": (
            "lever reference: MCAP (docs/design.md §4.3), CSV with header t_s,p_ref_bar, "
            "or with `channel` a logger's channel table")},
        "channel": {"type": "array", "items": {"type": "string"}, "description": (
            "repeatable NAME=COLUMN: read the file as a logger's channel table (metadata "
            "rows, names row, optional units row; `,` `;` or tab), bbw channel NAME from "
            f"column COLUMN; NAME one of {', '.join(CHANNELS)}; p_ref_bar required, t_s "
            "defaults to a column Time, t or t_s"),
            "examples": [["p_ref_bar=Brake Press F"]]},
        "unit": {"type": "array", "items": {"type": "string"}, "description": (
            "repeatable NAME=UNIT, with `channel`: the unit of a mapped column instead "
            "of the units row (pressures bar, psi, kPa, MPa; t_s s, ms, min; x_mm mm, "
            "cm, m; i_a A, mA; distance_m m, km)"), "examples": [["p_ref_bar=psi"]]},
    },
}


def lap_public(row: LapRow) -> LapPublic:
    """The API view of a lap row."""
    return LapPublic(**{**rounded(vars(row)),
                        "created_at": datetime.fromtimestamp(row.created_at, UTC)})


def lap_source(row: LapRow) -> LapSource:
    """The provenance of a lap that a session or batch names."""
    return LapSource(id=row.id, filename=row.filename, metadata=row.metadata)


def _display_name(name: str | None) -> str:
    """The uploaded file's name, for display only: no directories or control characters."""
    base = (name or "").replace("\\", "/").rsplit("/", 1)[-1]
    base = _UNSAFE.sub("_", base).strip()
    return (base or "upload")[:200]


def _channel_maps(upload: Upload) -> tuple[dict[str, str], dict[str, str]]:
    """The channel map and the unit overrides of the form; 422 naming the bad item."""
    items, unit_items = upload.fields.get("channel", []), upload.fields.get("unit", [])
    if not items:
        if unit_items:
            raise InvalidInputError(("body", "unit"), "a unit needs a channel map (channel "
                                    "fields, e.g. p_ref_bar=Brake Press F)", value=unit_items)
        return {}, {}
    try:
        channels = parse_channel_map(items)
    except ValueError as exc:
        raise InvalidInputError(("body", "channel"), str(exc), value=items) from None
    try:
        units = parse_unit_map(unit_items, channels)
    except ValueError as exc:
        raise InvalidInputError(("body", "unit"), str(exc), value=unit_items) from None
    return channels, units


def _content_key(sha256: str, channels: dict[str, str], units: dict[str, str]) -> str:
    """What an upload is identified by: its content's SHA-256, and the map it was read
    with (the same table read with another map is another lap)."""
    if not channels:
        return sha256
    mapping = json.dumps([sorted(channels.items()), sorted(units.items())])
    return hashlib.sha256(f"{sha256}\n{mapping}".encode()).hexdigest()


@router.post("", status_code=201, response_model=LapPublic, summary="Upload a lap",
             openapi_extra={"requestBody": {"required": True, "content": {
                 "multipart/form-data": {"schema": UPLOAD_FORM}}}},
             responses={200: {"model": LapPublic, "description": "the same content was"
                              " already stored: that lap"}, **error_responses(401, 413)})
async def upload_lap(state: State, request: Request, response: Response) -> LapPublic:
    """Store a logged lap's lever reference for sessions and batches.

    The format is told by the content (MCAP magic bytes), not the file name. With
    ``channel`` fields the file is a logger's channel table, read with that map (and the
    ``unit`` overrides) and stored as a lever MCAP in bbw's units (``format`` ``mcap``).
    413 if it is over ``BBW_MAX_UPLOAD_MB``; 422 with the reason if it is corrupt,
    truncated or not a valid lever reference, or the map names an unknown channel, column
    or unit. A file whose content (with the same map) is already stored is not stored
    again: the answer is the existing lap, with 200 instead of 201.
    """
    tmp = state.store.tmp_path(".upload")
    converted = state.store.tmp_path(".mcap")
    dest: Path | None = None
    try:
        upload = await receive_upload(request, tmp, limit=state.settings.max_upload_bytes)
        channels, units = _channel_maps(upload)
        key = _content_key(upload.sha256, channels, units)
        existing = await run_in_threadpool(state.store.lap_by_content, key)
        if existing is not None:
            response.status_code = 200
            return lap_public(existing)
        table = TableImport(channels, units, str(converted)) if channels else None
        info = await state.engine.inspect_lap(str(tmp), table)
        if isinstance(info, LapRejected):
            kind = "truncated_file" if info.truncated else "invalid_lap_file"
            raise InvalidInputError(("body", "file"), info.error, value=upload.filename,
                                    kind=kind)
        lap_id = new_id()
        dest = state.store.lap_file(lap_id, info.format)
        os.replace(tmp if table is None else converted, dest)
        row = await run_in_threadpool(
            lambda: state.store.create_lap(
                lap_id, info, filename=_display_name(upload.filename),
                size_bytes=upload.size_bytes, sha256=key,
            )
        )
        if row.id != lap_id:  # the same content was stored meanwhile: that one wins
            response.status_code = 200
        else:
            dest = None  # recorded: keep it
    finally:
        tmp.unlink(missing_ok=True)
        converted.unlink(missing_ok=True)
        if dest is not None:
            dest.unlink(missing_ok=True)
    return lap_public(row)


@router.get("", response_model=list[LapPublic], summary="List laps")
async def list_laps(
    state: State,
    limit: Limit = 100,
    offset: Offset = 0,
) -> list[LapPublic]:
    """Uploaded laps, newest first."""
    return [lap_public(r) for r in state.store.list_laps(limit=limit, offset=offset)]


@router.get("/{lap_id}", response_model=LapPublic, summary="Show a lap",
            responses=error_responses(404))
async def get_lap(lap_id: str, state: State) -> LapPublic:
    """One uploaded lap."""
    return lap_public(state.store.get_lap(lap_id))


@router.delete("/{lap_id}", status_code=204, summary="Delete a lap",
               responses=error_responses(401, 404, 409))
async def delete_lap(lap_id: str, state: State) -> Response:
    """Delete an uploaded lap and its file; 409 while a queued or running session or
    batch uses it. Finished sessions and batches keep its id."""
    check_id("lap", lap_id)
    await run_in_threadpool(state.store.delete_lap, lap_id)
    return Response(status_code=204)
