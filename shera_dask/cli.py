"""The ``shera-dask`` command line.

Each sub-command lives in its own module of :mod:`shera_dask.commands`
exposing ``add_parser(subparsers)`` (which registers the sub-command and sets
``func``) so that the dispatcher stays small.  Deliberate errors
(:class:`shera_dask.errors.SheraError`) are printed as one line and exit 2.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Collection

from .errors import SheraError

#: sub-command modules, in the order ``--help`` lists them
COMMANDS = ("run", "simulate", "fit", "validate", "plot", "info", "cluster_script")


class _Listed(Exception):
    """Raised by :class:`_HelpLineOnly` once a sub-command is listed."""


class _HelpLineOnly:
    """Stands in for the sub-parsers action when a command's options are not needed.

    It registers the command with its name and one-line help and stops the
    command's ``add_parser`` there (every ``add_parser`` starts with
    ``subparsers.add_parser(NAME, help=...)``), so that ``shera-dask --help``
    or ``shera-dask run`` never imports what other commands' options need
    (numpy for ``simulate``'s noise flags, for instance).
    """

    def __init__(self, subparsers):
        self._subparsers = subparsers

    def add_parser(self, name, **kwargs):
        self._subparsers.add_parser(name, help=kwargs.get("help"))
        raise _Listed


def build_parser(full: Collection[str] | None = None) -> argparse.ArgumentParser:
    """The ``shera-dask`` parser.

    Parameters
    ----------
    full : collection of str, optional
        The sub-commands (as typed, e.g. ``"cluster-script"``) whose options are
        built; the others are listed by name and help line only.  Default: all.
    """
    from . import __version__

    parser = argparse.ArgumentParser(
        prog="shera-dask",
        description="SHERA shear-calibration simulations of real HST COSMOS galaxies.",
    )
    parser.add_argument("--version", action="version", version=f"shera-dask {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        try:
            module = importlib.import_module(f"shera_dask.commands.{name}")
        except ModuleNotFoundError as exc:  # a command whose module is not written yet
            if exc.name != f"shera_dask.commands.{name}":
                raise
            continue
        if full is None or name.replace("_", "-") in full:
            module.add_parser(sub)
        else:
            try:
                module.add_parser(_HelpLineOnly(sub))
            except _Listed:
                pass
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or (argv[0].startswith("-") and argv[0] not in ("-h", "--help", "--version")):
        # `shera-dask` alone, or with run options only, runs the main job
        argv = ["run", *argv]
    parser = build_parser(() if argv[0].startswith("-") else (argv[0],))
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 1
    try:
        return int(args.func(args) or 0)
    except SheraError as exc:
        print(f"shera-dask {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"shera-dask {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
