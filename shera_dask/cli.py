"""The ``shera-dask`` command line.

Each sub-command lives in its own module of :mod:`shera_dask.commands`
exposing ``add_parser(subparsers)`` (which registers the sub-command and sets
``func``) so that the dispatcher stays small; only the typed command's module
is imported.  Deliberate errors
(:class:`shera_dask.errors.SheraError`) are printed as one line and exit 2.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
import warnings
from collections.abc import Collection

from . import __version__
from .commands import COMMANDS, module_name
from .errors import SheraError, command_line


def build_parser(full: Collection[str] | None = None) -> argparse.ArgumentParser:
    """The ``shera-dask`` parser.

    Parameters
    ----------
    full : collection of str, optional
        The sub-commands (as typed, e.g. ``"cluster-script"``) whose options are
        built, each by its module's ``add_parser``; the others are listed by name
        and help line only (:data:`~shera_dask.commands.COMMANDS`), without importing
        their modules, so that ``shera-dask --help`` or ``shera-dask run`` never
        imports what other commands need.  Default: all.
    """
    parser = argparse.ArgumentParser(
        prog="shera-dask",
        description="SHERA shear-calibration simulations of real HST COSMOS galaxies.",
    )
    parser.add_argument("--version", action="version", version=f"shera-dask {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, help_line in COMMANDS.items():
        if full is None or name in full:
            importlib.import_module(module_name(name)).add_parser(sub)
        else:
            sub.add_parser(name, help=help_line)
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
    prefix = f"shera-dask {args.command}"
    with warnings.catch_warnings():
        _show_warnings_as_notices(prefix)
        # the command as typed, for the commands a message suggests (run: without --overwrite / --resume)
        again = ["shera-dask", *(a for a in argv if a not in ("--overwrite", "--resume"))]
        try:
            rc = int(args.func(args) or 0)
            sys.stdout.flush()  # here, so that a closed pipe is seen here and not at exit
            return rc
        except BrokenPipeError:
            return _pipe_closed()
        except SheraError as exc:
            # a refusal that a corrected command avoids says that command (e.g. without --resume)
            suggestion = f": `{command_line(again)}`" if getattr(exc, "suggest_again", False) else ""
            return _error(prefix, _one_line(exc) + suggestion + _plan_note(exc, again))
        except OSError as exc:  # files and folders: "No such file or directory: 'x'"
            where = f": {exc.filename!r}" if getattr(exc, "filename", None) else ""
            return _error(prefix, f"{exc.strerror or exc}{where}" + _plan_note(exc, again))
        except KeyboardInterrupt as exc:
            hint = ""
            if args.command == "run":
                # here, not at the top: replacement imports store (zarr, xarray), which --help must not load
                from .replacement import interruption_message

                hint = "; " + interruption_message(getattr(exc, "output_plan", None), again)
            print(f"\n{prefix}: interrupted{hint}", file=sys.stderr)
            return 130
        except Exception as exc:  # noqa: BLE001 - a bug: still one line, the traceback on request
            if os.environ.get(TRACEBACK_VARIABLE):
                raise
            return _error(prefix, f"unexpected {type(exc).__name__}: {_one_line(exc)} (a shera-dask bug; "
                                  f"set {TRACEBACK_VARIABLE}=1 for the traceback and report it)"
                          + _plan_note(exc, again))


#: exit status when the reader of standard output went away (``shera-dask fit ... | head``):
#: 128 + SIGPIPE, what a shell reports for a program that the signal ended
PIPE_CLOSED_STATUS = 141


def _pipe_closed() -> int:
    """Stop quietly once standard output's reader has closed the pipe (no ``error: Broken pipe``).

    What is still buffered cannot be written: standard output is pointed at
    ``/dev/null`` so that Python's own flush at exit does not fail again.
    """
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):  # no file descriptor (a test's captured stdout)
        pass
    return PIPE_CLOSED_STATUS


#: environment variable that lets unexpected errors end in their traceback
TRACEBACK_VARIABLE = "SHERA_DASK_TRACEBACK"


def _plan_note(exc: BaseException, again) -> str:
    """``; the old store ... is untouched; ...`` for an error that left a replacement unfinished, else ``""``."""
    plan = getattr(exc, "output_plan", None)
    if plan is None:
        return ""
    # here, not at the top: replacement imports store (zarr, xarray), which --help must not load
    from .replacement import failure_note

    note = failure_note(plan, again)
    return f"; {note}" if note else ""


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


def _error(prefix: str, message: str) -> int:
    print(f"{prefix}: error: {message}", file=sys.stderr)
    return 2


def _show_warnings_as_notices(prefix: str) -> None:
    """Print every warning as one line ``shera-dask CMD: note: ...`` (no source line, no file:line).

    Inside a ``warnings.catch_warnings()`` block.  astropy, when imported, replaces
    ``warnings.showwarning`` by its logger (``WARNING: ... [module]``, messages over several
    lines): the commands that read FITS files import it first, so that ours is the one in place.
    """
    def notice(message, category, filename, lineno, file=None, line=None):
        text = _one_line(message) if isinstance(message, Warning) else " ".join(str(message).split())
        print(f"{prefix}: note: {text}", file=sys.stderr if file is None else file)

    if prefix.split()[-1] in FITS_COMMANDS:
        # astropy wraps warnings.showwarning on import: before ours, not after (here, not at the top: a
        # heavy import that --help and the other commands do not need; the command's module has usually
        # imported it already)
        import astropy  # noqa: F401

    warnings.showwarning = notice


#: the commands that read FITS files (and import astropy anyway)
FITS_COMMANDS = ("run", "simulate", "validate", "info")


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
