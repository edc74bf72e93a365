"""The ``logosp`` command line: one subcommand per pipeline stage.

Each subcommand lives in its own module ``logosp.cli.<name>`` that defines
``register(subparsers)``; the parser it adds sets ``func=run`` where ``run(args) -> int``.
Errors derived from :class:`logosp.exceptions.LogospError` print one line and exit 2.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from logosp import __version__
from logosp.exceptions import LogospError

__all__ = ["main", "build_parser"]

#: Subcommand modules, in the order of the pipeline.
_COMMANDS = (
    "prepare",
    "features",
    "superpoints",
    "train",
    "evaluate",
    "predict",
    "view",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="logosp",
        description="Unsupervised 3D semantic segmentation (LogoSP) at dataset scale.")
    parser.add_argument("--version", action="version", version=f"logosp {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in _COMMANDS:
        importlib.import_module(f"logosp.cli.{name}").register(sub)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 1
    from logosp.utils.threads import limit_torch_threads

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
