"""The sub-commands of ``shera-dask``; each module registers one (``add_parser(subparsers)``).

Shared help helpers: :func:`plain` turns a module docstring into plain text for ``--help``,
:class:`DefaultsHelpFormatter` adds ``(default: X)`` only where it says something.
"""

from __future__ import annotations

import argparse
import re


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
