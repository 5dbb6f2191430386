"""The test extras (pyproject ``[project.optional-dependencies] test``): import them or fail loudly.

GalSim (the independent reference), matplotlib and dask-jobqueue are test dependencies.  A test
that needs one calls :func:`require` instead of ``pytest.importorskip``: a missing extra is a
FAILURE in CI (``CI=true``, as ``.ci/run`` sets it), when ``SHERA_REQUIRE_EXTRAS=1``, and whenever
any other test extra is importable (the extras are installed, so a missing one is a broken
install).  Only where none of them is installed outside CI does the test skip, with the reason.
"""

from __future__ import annotations

import importlib
import os
import re
import tomllib
from pathlib import Path

import pytest

#: distribution name -> module name, where they differ
_MODULE_OF = {"dask-jobqueue": "dask_jobqueue"}


def test_extras() -> list[str]:
    """Module names of the test extras beyond pytest, read from pyproject.toml."""
    pyproject = Path(__file__).resolve().parents[1] / "pyproject.toml"
    reqs = tomllib.loads(pyproject.read_text())["project"]["optional-dependencies"]["test"]
    names = [re.split(r"[<>=!~\[; ]", r, maxsplit=1)[0].strip() for r in reqs]
    return [_MODULE_OF.get(n, n.replace("-", "_")) for n in names if n != "pytest"]


test_extras.__test__ = False  # not a test


def _importable(name: str) -> bool:
    try:
        importlib.import_module(name)
    except ImportError:
        return False
    return True


def required_by_environment() -> str | None:
    """Why a missing test extra must fail here (None: it may skip)."""
    if os.environ.get("CI", "").lower() in ("true", "1"):
        return "CI is set"
    if os.environ.get("SHERA_REQUIRE_EXTRAS") == "1":
        return "SHERA_REQUIRE_EXTRAS=1"
    return None


def require(name: str):
    """Import and return the test extra ``name``, or fail (or, outside CI with no extras, skip)."""
    try:
        return importlib.import_module(name)
    except ImportError as err:
        error = f"{type(err).__name__}: {err}"
    why = required_by_environment()
    if why is None:
        present = [m for m in test_extras() if m != name and _importable(m)]
        if present:
            why = f"the other test extras ({', '.join(present)}) are installed"
    message = (f"test extra {name!r} cannot be imported ({error}); install the test extras with "
               f"pip install '.[test]'")
    if why is not None:
        pytest.fail(f"{message} -- this is a failure, not a skip, because {why}", pytrace=False)
    pytest.skip(f"{message} (skipped: no test extra is installed and CI is not set)", allow_module_level=True)
