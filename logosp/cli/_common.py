"""What every subcommand's parser shares: help built from its module docstring, the way a
list is written on the command line, ``--device``, and the one rule for path arguments
(:func:`locate`)."""

from __future__ import annotations

import argparse
import re

__all__ = ["add_command", "add_device_argument", "comma_list", "help_text", "locate",
           "location"]


def help_text(text: str) -> str:
    """A docstring's reStructuredText as terminal text.

    Inline literals lose their double backquotes, a literal block's ``::`` becomes ``:``, and
    a cross-reference role shows its target (the last name only where the target starts
    with ``~``, as Sphinx renders it).
    """
    text = re.sub(r":[a-z]+:`(~?)([^`]*?)`",
                  lambda m: m.group(2).rsplit(".", 1)[-1] if m.group(1) else m.group(2), text)
    text = text.replace("``", "")
    return re.sub(r"::$", ":", text, flags=re.MULTILINE)


def add_command(subparsers, name: str, doc: str, help: str) -> argparse.ArgumentParser:
    """Add the subcommand ``name`` with its module docstring as its ``--help``.

    Parameters
    ----------
    subparsers
        What ``ArgumentParser.add_subparsers`` returned.
    name : str
    doc : str
        The subcommand module's ``__doc__``: its first paragraph is the description, the rest
        (the examples and what the command writes) the epilog.
    help : str
        One line for ``logosp --help``.

    Returns
    -------
    argparse.ArgumentParser
    """
    head, _, rest = doc.strip().partition("\n\n")
    # Raw: the examples are laid out by hand and argparse would re-wrap them into one line.
    return subparsers.add_parser(name, help=help, description=help_text(head),
                                 epilog=help_text(rest.strip()) or None,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)


def comma_list(text: str) -> list:
    """An argparse ``type``: ``"a,b,c"`` as ``["a", "b", "c"]``.

    Every list option is written this way (``--scenes a,b``): one argument, so it never
    swallows a positional argument that follows it. Blanks around names are dropped, and so
    are repeats (a scene named twice would be processed or counted twice).

    Raises
    ------
    argparse.ArgumentTypeError
        ``text`` holds no name (argparse reports it as a usage error, exit status 2).
    """
    names = []
    for part in text.split(","):
        part = part.strip()
        if part and part not in names:
            names.append(part)
    if not names:
        raise argparse.ArgumentTypeError(f"expected comma-separated names like a,b,c; got "
                                         f"{text!r}")
    return names


def add_device_argument(p, what: str = "the network") -> None:
    """``--device``, default ``auto``; resolve it with
    :func:`logosp.utils.device.resolve_device`."""
    p.add_argument("--device", default="auto",
                   help=f"device of {what}: auto (CUDA when available, else cpu; the "
                        "default), cpu, cuda or cuda:N")


def location(value, option: str, *, must_exist: bool = False):
    """A path argument as the stages take it: a bucket URI (``s3://``, ``gs://``) checked
    now, a local path made absolute (``~`` expanded) so that Ray tasks started elsewhere
    read the same folder.

    Parameters
    ----------
    value : str or None
        What was given (None passes through).
    option : str
        The option, for messages (``"--store"``).
    must_exist : bool, default=False
        For a URI: something must be at or under it.

    Returns
    -------
    str or None
        The URI as given, or the absolute local path.

    Raises
    ------
    InputError
        A URI whose bucket is missing, whose credentials are refused or whose endpoint
        cannot be reached (:func:`logosp.utils.fs.check_uri`; one line, before any work).
    ConfigError
        A relative local path under ``ray job submit``: it names Ray's temporary copy of
        the working directory, which other nodes do not share.
    """
    from logosp.distributed.nodes import absolute_path
    from logosp.utils.fs import check_uri, is_uri

    if value is None:
        return None
    if is_uri(value):
        check_uri(value, option, must_exist=must_exist)
        return str(value)
    return absolute_path(value, option)


def locate(args, *names: str, must_exist=()) -> None:
    """Replace each ``args.<name>`` by its :func:`location` (the option ``--name`` with
    ``_`` as ``-``); ``must_exist`` names those that must hold something."""
    for name in names:
        option = "--" + name.replace("_", "-")
        setattr(args, name, location(getattr(args, name), option,
                                     must_exist=name in must_exist))
