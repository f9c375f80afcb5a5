"""The ``bbw`` console script: the commands of :mod:`bbw.sessions.cli.main` plus ``bbw serve``.

It lives here, not in ``sessions``, because ``sessions`` must not import ``server``.
"""

from __future__ import annotations

import sys

from bbw.server.serve_cli import add_parser as add_serve_parser
from bbw.sessions.cli.main import build_parser, requested_command, run_command

__all__ = ["main"]


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``bbw``."""
    parser = build_parser(extensions=(add_serve_parser,), command=requested_command(argv))
    return run_command(parser, argv)


if __name__ == "__main__":
    sys.exit(main())
