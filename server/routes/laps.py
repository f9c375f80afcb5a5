"""``/laps``: upload a lever reference (MCAP or CSV), list, show, delete.

An upload is copied to ``tmp/``, read and checked in a worker process
(:func:`bbw.sessions.io.lever.read_lever`: CRCs, truncation, samples), and only then moved to
``laps/<id>.<format>`` and recorded. A rejected file leaves nothing behind: 413 over the
size limit, 422 with the reason for a corrupt, truncated or invalid file.
"""

from __future__ import annotations

import hashlib
import os
import re
from datetime import UTC, datetime
from pathlib import Path
from typing import Annotated, BinaryIO

from fastapi import APIRouter, File, Response, UploadFile
from starlette.concurrency import run_in_threadpool

from bbw.server.deps import State
from bbw.server.errors import InvalidInputError, PayloadTooLargeError
from bbw.server.records import LapRow
from bbw.server.schemas import LapPublic, LapSource, Limit, Offset, error_responses, rounded
from bbw.server.store import check_id, new_id
from bbw.server.worker import LapRejected

__all__ = ["lap_public", "lap_source", "router"]

router = APIRouter(prefix="/laps", tags=["laps"], responses=error_responses(422, 503))
_UNSAFE = re.compile(r"[\x00-\x1f\x7f/\\]")
_COPY_CHUNK = 1024 * 1024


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


def _copy(source: BinaryIO, dest: Path, limit: int) -> tuple[int, str]:
    """Copy at most ``limit`` bytes; the size and the SHA-256 of the content;
    :class:`PayloadTooLargeError` past the limit."""
    size = 0
    digest = hashlib.sha256()
    source.seek(0)
    with open(dest, "wb") as out:
        while chunk := source.read(_COPY_CHUNK):
            size += len(chunk)
            digest.update(chunk)
            if size > limit:
                raise PayloadTooLargeError(
                    f"the file is larger than the upload limit of {limit / 2**20:g} MiB"
                " (BBW_MAX_UPLOAD_MB)"
                )
            out.write(chunk)
    return size, digest.hexdigest()


@router.post("", status_code=201, response_model=LapPublic, summary="Upload a lap",
             responses={200: {"model": LapPublic, "description": "the same content was"
                              " already stored: that lap"}, **error_responses(401, 413)})
async def upload_lap(
    state: State,
    response: Response,
    file: Annotated[UploadFile, File(description="lever reference: MCAP (docs/design.md "
                                                 "§4.3) or CSV with header t_s,p_ref_bar")],
) -> LapPublic:
    """Store a logged lap's lever reference for sessions and batches.

    The format is told by the content (MCAP magic bytes), not the file name. 413 if it
    is over ``BBW_MAX_UPLOAD_MB``; 422 with the reason if it is corrupt, truncated or not
    a valid lever reference. A file whose content is already stored is not stored
    again: the answer is the existing lap, with 200 instead of 201.
    """
    limit = state.settings.max_upload_bytes
    if file.size is not None and file.size > limit:
        raise PayloadTooLargeError(
            f"the file is larger than the upload limit of {limit / 2**20:g} MiB"
                " (BBW_MAX_UPLOAD_MB)"
        )
    tmp = state.store.tmp_path(".upload")
    dest: Path | None = None
    try:
        size, sha256 = await run_in_threadpool(_copy, file.file, tmp, limit)
        existing = await run_in_threadpool(state.store.lap_by_content, sha256)
        if existing is not None:
            response.status_code = 200
            return lap_public(existing)
        info = await state.engine.inspect_lap(str(tmp))
        if isinstance(info, LapRejected):
            kind = "truncated_file" if info.truncated else "invalid_lap_file"
            raise InvalidInputError(("body", "file"), info.error, value=file.filename,
                                    kind=kind)
        lap_id = new_id()
        dest = state.store.lap_file(lap_id, info.format)
        os.replace(tmp, dest)
        row = await run_in_threadpool(
            lambda: state.store.create_lap(
                lap_id, info, filename=_display_name(file.filename), size_bytes=size,
                sha256=sha256,
            )
        )
        if row.id != lap_id:  # the same content was stored meanwhile: that one wins
            response.status_code = 200
        else:
            dest = None  # recorded: keep it
    finally:
        tmp.unlink(missing_ok=True)
        if dest is not None:
            dest.unlink(missing_ok=True)
        await file.close()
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
