"""The sub-commands of ``shera-dask``; each module registers one (``add_parser(subparsers)``).

:data:`COMMANDS` names every sub-command with its one-line help: ``shera-dask --help`` lists them
from it without importing any command module, and each module's ``add_parser`` registers its
command through :func:`add_command`, which takes the help line from it.

Shared help helpers: :func:`plain` turns a module docstring into plain text for ``--help``,
:class:`DefaultsHelpFormatter` adds ``(default: X)`` only where it says something.
"""

from __future__ import annotations

import argparse
import re

#: sub-command (as typed) -> its one-line help, in the order ``shera-dask --help`` lists them;
#: the module of ``NAME`` is ``shera_dask.commands.<NAME with - as _>``
COMMANDS = {
    "run": "simulate and measure a catalogue for a target survey (Dask workflow -> Zarr store)",
    "simulate": "simulate one galaxy at one shear and rotation (SHERA's single-galaxy mode)",
    "measure": "measure a finished run's stored images with another estimator",
    "fit": "fit the shear calibration bias m, c of a run's measurements",
    "check": "verify a store's chunks against their checksums (read-only)",
    "validate": "run the paper's technical validation tests (section 8)",
    "plot": "draw the run's figures (needs matplotlib)",
    "info": "summarise a galaxy catalogue (counts, stamp sizes, magnitudes, pixel scale)",
    "cluster-script": "print the batch job script a dask-jobqueue cluster would submit",
}


def module_name(command: str) -> str:
    """The module that defines ``command`` (as typed, e.g. ``cluster-script``)."""
    return f"{__name__}.{command.replace('-', '_')}"


def add_command(subparsers, name: str, description: str, **kwargs) -> argparse.ArgumentParser:
    """Register sub-command ``name`` with its :data:`COMMANDS` help line and ``description``
    (``--help``'s text; other keywords go to ``add_parser``)."""
    return subparsers.add_parser(name, help=COMMANDS[name], description=description, **kwargs)


def plain(doc: str | None, paragraphs: int = 1) -> str:
    """The first ``paragraphs`` paragraphs of a docstring without reST markup (````x```` -> x, :func:`x` -> x)."""
    text = "\n\n".join((doc or "").strip().split("\n\n")[:paragraphs])
    text = re.sub(r":\w+:`~?([^`]+)`", r"\1", text)
    text = text.replace("``", "")
    return " ".join(text.split())


class DefaultsHelpFormatter(argparse.HelpFormatter):
    """Append ``(default: X)`` to an option's help unless it is required, has no default
    (None, False, []), is suppressed, or its help already names the default."""

    def _get_help_string(self, action):
        help_text = action.help or ""
        no_default = action.default is None or action.default is False or action.default == [] \
            or action.default == argparse.SUPPRESS
        if (action.required or no_default or "default" in help_text
                or "%(default)" in help_text or not action.option_strings):
            return help_text
        return f"{help_text} (default: %(default)s)"
