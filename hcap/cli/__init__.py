"""The ``hcap`` command line: one program with subcommands.

Exit status: 0 on success, 2 on usage errors (argparse), 1 on bad input, with one line on stderr
naming the file and the problem.  Each command group has its parser in :mod:`hcap.cli.commands`
(a ``register(subparsers)`` importing only argparse, so ``hcap --help`` and usage errors are quick)
and its handlers in a module of :mod:`hcap.cli` (with their imports at module level); a parser names
its handler as ``"module:function"``, imported here by name when the command runs
(docs/decisions/cli-handlers-by-name.md).
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from hcap import __version__
from hcap.errors import user_error_line

# One parser module per command group; each registers its parsers and sets ``handler`` to its
# handler's "module:function".
COMMAND_MODULES = [
    "hcap.cli.commands.sync",
    "hcap.cli.commands.calibrate",
    "hcap.cli.commands.face",
    "hcap.cli.commands.landmarks",
    "hcap.cli.commands.body",
    "hcap.cli.commands.capture",
    "hcap.cli.commands.batch",
]

log = logging.getLogger("hcap")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="hcap",
        description="Markerless synchronized body and face capture with a depth camera and a long-focus colour camera.",
    )
    parser.add_argument("--version", action="version", version=f"hcap {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-vv for debug)")
    parser.add_argument("-q", "--quiet", action="store_true", help="only warnings and errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def resolve_handler(handler: str):
    """The function a parser names as ``"module:function"``, its module imported now."""
    module, _, name = handler.partition(":")
    return getattr(importlib.import_module(module), name)


def setup_logging(verbose: int = 0, quiet: bool = False) -> None:
    level = logging.WARNING if quiet else (logging.DEBUG if verbose > 1 else logging.INFO)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    setup_logging(args.verbose, args.quiet)
    try:
        rc = resolve_handler(args.handler)(args)
    except KeyboardInterrupt:
        print(f"hcap {args.command}: interrupted", file=sys.stderr)
        return 130
    except BaseException as exc:   # noqa: BLE001 - bugs re-raised by user_error_line
        line = user_error_line(exc)
        if line is None:
            raise
        print(f"hcap {args.command}: error: {line}", file=sys.stderr)
        return 1
    return int(rc or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
