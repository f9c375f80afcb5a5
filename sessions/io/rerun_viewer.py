"""The Rerun viewer as a child process: the command line of the real ``rerun`` binary
bound to 127.0.0.1, and the URLs an SDK stream and a browser use to reach it."""

from __future__ import annotations

import shutil
import sys
from pathlib import Path
from urllib.parse import quote

__all__ = ["grpc_url", "rerun_executable", "spawn_viewer_command", "web_viewer_url"]



def _check_port(name: str, port: int) -> int:
    if isinstance(port, bool) or not isinstance(port, int) or not (0 < port < 65536):
        raise ValueError(f"{name}={port!r} must be an integer port in 1..65535")
    return port


def rerun_executable() -> str:
    """The ``rerun`` binary itself, not the venv's Python wrapper script.

    The ``bin/rerun`` console script of rerun-sdk starts the binary as a child process
    and does not forward signals, so terminating it would orphan the viewer.
    """
    try:
        import rerun_cli
    except ImportError:  # pragma: no cover - rerun-sdk always ships rerun_cli
        pass
    else:
        binary = Path(rerun_cli.__file__).with_name(
            "rerun.exe" if sys.platform == "win32" else "rerun"
        )
        if binary.is_file():
            return str(binary)
    return shutil.which("rerun") or "rerun"


def spawn_viewer_command(
    *,
    grpc_port: int,
    web_port: int,
    memory_limit: str = "500MiB",
    executable: str | None = None,
) -> list[str]:
    """The argv of the headless viewer server that ``bbw serve`` supervises.

    It hosts the gRPC proxy (SDK streams in, viewers read) and the web viewer over
    HTTP, both bound to 127.0.0.1; it opens no window.

    Parameters
    ----------
    grpc_port : int
        Port of the gRPC proxy, 1..65535.
    web_port : int
        Port of the web viewer's HTTP server, 1..65535.
    memory_limit : str, optional
        How much the server buffers for late-arriving viewers before dropping the oldest
        data, e.g. ``"500MiB"`` or ``"10%"``.
    executable : str, optional
        The ``rerun`` binary; by default the one shipped with the installed rerun-sdk.

    Returns
    -------
    list of str
    """
    _check_port("grpc_port", grpc_port)
    _check_port("web_port", web_port)
    if grpc_port == web_port:
        raise ValueError(f"grpc_port and web_port are both {grpc_port}; they must differ")
    if not memory_limit.strip():
        raise ValueError(f"memory_limit={memory_limit!r} must not be empty")
    return [
        executable or rerun_executable(),
        "--serve-web",
        "--bind",
        "127.0.0.1",
        "--port",
        str(grpc_port),
        "--web-viewer-port",
        str(web_port),
        "--server-memory-limit",
        memory_limit,
    ]


def grpc_url(grpc_port: int) -> str:
    """The SDK's URL of the local gRPC proxy, ``rerun+http://127.0.0.1:G/proxy``."""
    return f"rerun+http://127.0.0.1:{_check_port('grpc_port', grpc_port)}/proxy"


def web_viewer_url(web_port: int, grpc_port: int) -> str:
    """The page of the local web viewer, connected to the local gRPC proxy.

    Parameters
    ----------
    web_port : int
        Port of the web viewer's HTTP server.
    grpc_port : int
        Port of the gRPC proxy.

    Returns
    -------
    str
        ``http://127.0.0.1:W/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3AG%2Fproxy``.
    """
    _check_port("web_port", web_port)
    return f"http://127.0.0.1:{web_port}/?url={quote(grpc_url(grpc_port), safe='')}"
