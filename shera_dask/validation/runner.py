"""The paper's section 8 tests in one run: :func:`run_validation` writes the report, the numbers and the
figures."""

from __future__ import annotations

import json
import pathlib
import time

import numpy as np

from .. import plots
from ..errors import InputError, TooFewGalaxies
from ..psf import KolmogorovPSF
from ..workflow import refuse_metadata_only
from .fourier_space import fourier_shear_accuracy
from .galaxies import as_catalog
from .noise_shear import cosmos_noise_test
from .reconvolution import (
    original_vs_rotated,
    pseudo_deconvolution_comparison,
    rotation_test,
)
from .report import NOT_RUN, STAGE_NAMES, checks, jsonable, report_markdown

__all__ = ["VALIDATION_TESTS", "run_validation"]

#: the tests ``run_validation(tests=...)`` and ``shera-dask validate --tests`` accept
VALIDATION_TESTS = ("fourier", "rotation", "orig_rot", "pd", "noise")


def run_validation(out_dir, *, catalog="bundled", max_galaxies=None, tests=None, figures=True,
                   noise_realizations=4, seed=0, stage=None):
    """Run the section 8 tests, write ``report.md``, ``results.json`` and the PNG figures.

    Parameters
    ----------
    out_dir : path
    catalog : str or Catalog
    max_galaxies : int, optional
        Use only the first galaxies of the catalogue.
    tests : iterable of str, optional
        Subset of ``fourier, rotation, orig_rot, pd, noise`` (default all).
    stage : callable, optional
        Called with a one-line message as each test starts (the command line prints them).

    Returns
    -------
    dict
        The per-test results, plus ``checks`` (the report's rows) and ``passed`` (all thresholds met).
    """
    if max_galaxies is not None and max_galaxies < 1:
        raise InputError(f"--galaxies {max_galaxies}: give at least 1 galaxy (or leave it out for all)")
    if isinstance(catalog, str):
        refuse_metadata_only(catalog)
    if stage is not None:
        stage(f"opening the catalogue {str(catalog)!r}")
    cat = as_catalog(catalog)  # inputs first: a bad catalogue leaves no report folder behind
    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    tests = tuple(tests or VALIDATION_TESTS)
    unknown = [t for t in tests if t not in VALIDATION_TESTS]
    if unknown:
        raise InputError(f"unknown validation test(s) {', '.join(map(repr, unknown))}; "
                         f"known: {', '.join(VALIDATION_TESTS)}")
    t0 = time.perf_counter()
    results = {"catalog": str(catalog), "errors": {}, "skipped": {}}
    runners = {
        "fourier": lambda: fourier_shear_accuracy(cat, max_galaxies=max_galaxies),
        "rotation": lambda: rotation_test(cat, max_galaxies=max_galaxies, seed=seed),
        "rotation_pixel": lambda: rotation_test(cat, target=KolmogorovPSF(1.4, 0.396), max_galaxies=max_galaxies,
                                                seed=seed),
        "orig_rot": lambda: original_vs_rotated(cat, max_galaxies=max_galaxies),
        "pd": lambda: pseudo_deconvolution_comparison(cat, max_galaxies=max_galaxies),
        "noise": lambda: cosmos_noise_test(cat if max_galaxies is None else _subset(cat, max_galaxies),
                                           realizations=noise_realizations, seed=seed),
    }
    for name in tests + (("rotation_pixel",) if "rotation" in tests else ()):
        if name not in runners:
            raise InputError(f"unknown validation test {name!r}; known: {sorted(runners)}")
        if stage is not None:
            stage(f"{STAGE_NAMES.get(name, name)} ({time.perf_counter() - t0:.0f} s so far)")
        try:
            results[name] = runners[name]()
        except TooFewGalaxies as exc:  # a test that cannot run on these galaxies: not a failure
            results["skipped"][name] = f"{NOT_RUN}: {exc}"
        except InputError as exc:
            results["errors"][name] = str(exc)
    results["elapsed_s"] = time.perf_counter() - t0
    figs = []
    if figures:
        if stage is not None:
            stage("drawing the figures")

        makers = {"fourier": plots.plot_fourier_accuracy, "rotation": plots.plot_rotation_test,
                  "orig_rot": plots.plot_orig_vs_rot, "pd": plots.plot_pd_comparison}
        for name, maker in makers.items():
            if results.get(name) and results[name].get("n", 1) > 0:  # no figure of zero galaxies
                p = out / f"validation_{name}.png"
                maker(results[name], p)
                figs.append(p)
    results["checks"] = checks(results)
    results["passed"] = all(r["passed"] is not False for r in results["checks"]) and not results["errors"]
    (out / "report.md").write_text(report_markdown(results, figs))
    (out / "results.json").write_text(json.dumps(jsonable(results), indent=1))
    results["figures"] = figs
    return results


def _subset(cat, n):
    """The first ``n`` galaxies of a catalogue (for the noise test, which takes a whole Catalog)."""
    return cat.subset(np.arange(min(int(n), len(cat))))
