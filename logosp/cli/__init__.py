"""The ``logosp`` command line: one subcommand per pipeline stage.

Each subcommand lives in its own module ``logosp.cli.<name>`` that defines
``register(subparsers)``; the parser it adds sets ``func=run`` where ``run(args) -> int``.
Errors derived from :class:`logosp.exceptions.LogospError` print one line and exit 2.
``--log-level`` (before or after the subcommand) sets what the ``logosp`` loggers print on
stderr, one line per record (:func:`logosp.utils.log.configure_logging`).
"""

from __future__ import annotations

import argparse
import importlib
import sys

from logosp import __version__
from logosp.exceptions import LogospError
from logosp.utils.log import LOG_LEVELS, configure_logging

__all__ = ["add_log_level_argument", "build_parser", "main"]

DEFAULT_LOG_LEVEL = "INFO"

#: Subcommand modules, in the order of the pipeline.
_COMMANDS = (
    "run",
    "prepare",
    "features",
    "superpoints",
    "train",
    "evaluate",
    "predict",
    "export",
    "view",
)


def add_log_level_argument(parser, default=DEFAULT_LOG_LEVEL) -> None:
    """``--log-level``: the level of the ``logosp`` loggers (case-insensitive)."""
    parser.add_argument("--log-level", type=str.upper, choices=LOG_LEVELS, default=default,
                        metavar="LEVEL",
                        help=f"what logosp logs on stderr: {', '.join(LOG_LEVELS)} "
                             f"(default {DEFAULT_LOG_LEVEL})")


def build_parser() -> argparse.ArgumentParser:
    """The ``logosp`` parser with every subcommand of :data:`_COMMANDS`."""
    parser = argparse.ArgumentParser(
        prog="logosp",
        description="Unsupervised 3D semantic segmentation (LogoSP) at dataset scale.")
    parser.add_argument("--version", action="version", version=f"logosp {__version__}")
    add_log_level_argument(parser)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in _COMMANDS:
        importlib.import_module(f"logosp.cli.{name}").register(sub)
    for p in sub.choices.values():
        # Also after the subcommand, where it is easy to add to a command line. SUPPRESS:
        # a subcommand that was not given it leaves the top-level value in place.
        add_log_level_argument(p, default=argparse.SUPPRESS)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 1
    from logosp.utils.threads import limit_torch_threads

    configure_logging(args.log_level)
    limit_torch_threads()
    try:
        return int(args.func(args) or 0)
    except LogospError as exc:
        print(f"logosp {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"logosp {args.command}: interrupted; finished outputs are kept, rerun to resume",
              file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
