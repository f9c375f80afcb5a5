"""``/docs`` that works offline when the Swagger UI files are installed locally.

FastAPI's own ``/docs`` page loads Swagger UI from a CDN, which a machine without
internet access cannot reach (the page stays blank; ``/openapi.json`` is complete either
way). When the ``swagger-ui-bundle`` package is installed, :func:`install_docs` serves its
files from ``/docs/static`` instead; otherwise FastAPI's page is kept.
"""

from __future__ import annotations

from pathlib import Path

from fastapi import FastAPI, HTTPException
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.responses import FileResponse, HTMLResponse

__all__ = ["install_docs", "local_swagger_dir"]

_FILES = ("swagger-ui-bundle.js", "swagger-ui.css")


def local_swagger_dir() -> Path | None:
    """The folder of a locally installed Swagger UI (``swagger-ui-bundle``), or None."""
    try:
        from swagger_ui_bundle import swagger_ui_path
    except ImportError:
        return None
    folder = Path(swagger_ui_path)
    return folder if all((folder / name).is_file() for name in _FILES) else None


def install_docs(app: FastAPI) -> bool:
    """Serve ``/docs`` from local files if there are any; True if it did.

    Call it on an app created with ``docs_url=None`` only when this returns True; see
    :func:`bbw.server.app.create_app`.
    """
    folder = local_swagger_dir()
    if folder is None:
        return False
    media = {"swagger-ui-bundle.js": "text/javascript", "swagger-ui.css": "text/css"}

    @app.get("/docs", include_in_schema=False)
    async def docs() -> HTMLResponse:
        return get_swagger_ui_html(
            openapi_url=app.openapi_url or "/openapi.json", title=f"{app.title} - docs",
            swagger_js_url="/docs/static/swagger-ui-bundle.js",
            swagger_css_url="/docs/static/swagger-ui.css", swagger_favicon_url="",
        )

    @app.get("/docs/static/{name}", include_in_schema=False)
    async def docs_static(name: str) -> FileResponse:
        if name not in media:
            raise HTTPException(status_code=404, detail=f"no docs file {name!r}")
        return FileResponse(folder / name, media_type=media[name])

    return True
