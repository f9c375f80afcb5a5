"""``bbw serve``: run the service with uvicorn.

``bbw serve [--host 127.0.0.1] [--port 8000] [--data-dir DIR] [--no-viewer] [--demo]``

Options override the ``BBW_*`` environment (:class:`bbw.server.settings.Settings`). With
``--demo`` a demo session (scenario ``lap``, live when the viewer runs) is submitted once
the server answers, and the dashboard and viewer URLs are printed. Wired into the ``bbw``
parser through :func:`add_parser`; ``python -m bbw.server.serve_cli`` runs it alone.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from pathlib import Path
from typing import Any

__all__ = ["add_parser", "cmd_serve", "main", "run_demo"]

_READY_TIMEOUT_S = 120.0


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Add the ``serve`` command to ``subparsers`` (from ``add_subparsers``)."""
    p: argparse.ArgumentParser = subparsers.add_parser(
        "serve", help="run the REST API, dashboard and Rerun viewer",
        description="Run the bbw service (FastAPI on uvicorn). Settings come from BBW_* "
        "environment variables; these options override them.",
    )
    _add_options(p)
    p.set_defaults(func=cmd_serve)
    return p


def _add_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--host", help="interface to listen on (default 127.0.0.1)")
    p.add_argument("--port", type=int, help="TCP port (default 8000)")
    p.add_argument("--data-dir", type=Path, help="database and session files (default ./data)")
    p.add_argument("--no-viewer", action="store_true", help="do not start the Rerun viewer")
    p.add_argument("--workers", type=int, help="worker processes (default: all cores)")
    p.add_argument("--demo", action="store_true",
                   help="submit a demo session once up and print the dashboard/viewer URLs")
    p.add_argument("--log-level", default="info",
                   choices=["critical", "error", "warning", "info", "debug"])


def _settings(args: argparse.Namespace) -> Any:
    from bbw.server.settings import Settings

    given = {
        "host": args.host, "port": args.port, "data_dir": args.data_dir,
        "workers": args.workers,
    }
    overrides: dict[str, Any] = {k: v for k, v in given.items() if v is not None}
    if args.no_viewer:
        overrides["viewer"] = False
    return Settings(**overrides)


def run_demo(base_url: str, *, token: str | None = None, out: Any = None) -> dict[str, Any]:
    """Wait for the server at ``base_url``, submit the demo session, print the URLs."""
    import httpx

    out = out or sys.stdout
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    deadline = time.monotonic() + _READY_TIMEOUT_S
    with httpx.Client(base_url=base_url, headers=headers, timeout=10.0) as client:
        while True:
            try:
                health = client.get("/health")
                if health.status_code == 200:
                    break
            except httpx.TransportError:
                pass
            if time.monotonic() > deadline:
                raise TimeoutError(f"{base_url} did not answer within {_READY_TIMEOUT_S:g} s")
            time.sleep(0.2)
        viewer = health.json().get("viewer", {})
        body = {"scenario": "lap", "live": bool(viewer.get("running"))}
        session: dict[str, Any] = client.post("/sessions", json=body).raise_for_status().json()
    print(f"dashboard:  {base_url}/", file=out)
    print(f"session:    {base_url}/sessions/{session['id']} ({'live' if body['live'] else 'whole'}"
          " lap)", file=out)
    if viewer.get("url"):
        print(f"viewer:     {viewer['url']}", file=out)
    else:
        print("viewer:     not running (--no-viewer, or see data_dir/viewer.log)", file=out)
    out.flush()
    return session


def cmd_serve(args: argparse.Namespace) -> int:
    """Run the server until interrupted; exit status 0."""
    import uvicorn

    from bbw.server.app import create_app
    from bbw.server.protocol import FD_RESERVE, guarded_protocol, raise_fd_limit

    settings = _settings(args)
    app = create_app(settings)
    max_connections = min(settings.max_connections, raise_fd_limit() - FD_RESERVE)
    protocol = guarded_protocol(header_timeout_s=settings.header_timeout_s,
                                max_connections=max(16, max_connections))
    config = uvicorn.Config(app, host=settings.host, port=settings.port,
                            log_level=args.log_level, lifespan="on", http=protocol,
                            timeout_keep_alive=max(1, round(settings.keep_alive_s)))
    server = uvicorn.Server(config)
    if args.demo:
        host = "127.0.0.1" if settings.host in ("0.0.0.0", "::", "") else settings.host
        base = f"http://{f'[{host}]' if ':' in host else host}:{settings.port}"

        def demo() -> None:
            try:
                run_demo(base, token=settings.token())
            except Exception as exc:  # noqa: BLE001 - a demo failure must not stop the server
                print(f"bbw serve: demo session failed: {exc}", file=sys.stderr)

        threading.Thread(target=demo, name="bbw-demo", daemon=True).start()
    server.run()
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m bbw.server.serve_cli [options]``."""
    parser = argparse.ArgumentParser(prog="bbw serve", description="Run the bbw service.")
    _add_options(parser)
    return cmd_serve(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
