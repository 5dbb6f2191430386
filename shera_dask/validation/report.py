"""The section 8 report: every number next to the paper's and this project's thresholds, as rows, Markdown
and JSON."""

from __future__ import annotations

import math
import pathlib

import numpy as np

__all__ = ["NOT_RUN", "PAPER", "STAGE_NAMES", "THRESHOLDS", "checks", "format_number", "jsonable", "report_markdown"]

#: the paper's numbers (section 8) for the report
PAPER = {
    "fourier_median_dg1_over_g1": 1.6e-5,
    "fourier_median_dg2": 1.5e-6,
    "fourier_68_dg1_over_g1": (-1.5e-3, 3.2e-3),
    "fourier_68_abs_dg2": 3.5e-4,
    "rotation_de1": -1.3e-6,
    "rotation_de2": 2.6e-6,
    "rotation_darea": -8e-7,
    "pd_e_rms": 0.36,
    "nopd_e_rms": 0.31,
    "nopd_e1_slope": 0.9,
    "nopd_r2_offset_at_limit": 0.15,
    "noise_dgamma_over_gamma": 0.01,
}
#: this project's acceptance thresholds for the section 8 tests (docs/interfaces.md)
THRESHOLDS = {
    "fourier_abs_median_dg1_over_g1": 1e-5,
    "fourier_68_abs_dg1_over_g1": 1e-4,
    "fourier_68_abs_dg2": 2e-5,
    "rotation_abs_de": 1e-6,
}
#: what each test is, for the stage lines of ``shera-dask validate``
STAGE_NAMES = {"fourier": "Fourier-space shear test (8.1)", "rotation": "random-rotation test (8.1)",
               "rotation_pixel": "random-rotation test with the pixel in the PSF",
               "orig_rot": "original vs rotated shapes (8.2.3)", "pd": "with / without pseudo-deconvolution (8.3)",
               "noise": "sheared COSMOS noise (8.5)"}


def format_number(x, spec=".2e"):
    """A reported number as text: ``spec`` for a real, ``(re, im)`` for a complex, ``[...]`` for a sequence."""
    if isinstance(x, (tuple, list)):
        return "[" + ", ".join(format_number(v, spec) for v in x) + "]"
    if isinstance(x, complex):
        return f"({x.real:{spec}}, {x.imag:{spec}})"
    return f"{x:{spec}}" if isinstance(x, (float, int, np.floating)) else str(x)


#: what a report row says when its number could not be computed from the galaxies given
NOT_RUN = "not run (too few galaxies)"


def _undefined(value) -> bool:
    """Whether a reported number (float, complex or a tuple of them) is NaN somewhere."""
    values = value if isinstance(value, (tuple, list)) else (value,)
    numbers = []
    for v in values:
        if isinstance(v, complex):
            numbers += [v.real, v.imag]
        elif isinstance(v, (float, int, np.floating)):
            numbers.append(float(v))
    return any(not math.isfinite(v) for v in numbers)


def checks(results) -> list[dict]:
    """Every reported number with the paper's value, the threshold and pass/fail (None: no threshold)."""
    rows = []

    def add(test, name, value, paper, threshold=None, passed=None):
        row = {"test": test, "quantity": name, "value": value, "paper": paper, "threshold": threshold,
               "passed": passed}
        if _undefined(value):  # e.g. no galaxy with R2 > 1/3 among a few: the test did not run
            row.update(passed=None, not_run=NOT_RUN)
        rows.append(row)

    f = results.get("fourier")
    if f:
        lo, hi = f["interval68_dg1_over_g1"]
        add("Fourier-space shear (8.1)", "median dg1/g1", f["median_dg1_over_g1"],
            PAPER["fourier_median_dg1_over_g1"], "abs <= 1e-5",
            abs(f["median_dg1_over_g1"]) <= THRESHOLDS["fourier_abs_median_dg1_over_g1"])
        add("Fourier-space shear (8.1)", "68% interval dg1/g1", (lo, hi), PAPER["fourier_68_dg1_over_g1"],
            "within +-1e-4", max(abs(lo), abs(hi)) <= THRESHOLDS["fourier_68_abs_dg1_over_g1"])
        add("Fourier-space shear (8.1)", "median dg2", f["median_dg2"], PAPER["fourier_median_dg2"])
        add("Fourier-space shear (8.1)", "68% of abs(dg2) below", f["abs68_dg2"], PAPER["fourier_68_abs_dg2"],
            "<= 2e-5", f["abs68_dg2"] <= THRESHOLDS["fourier_68_abs_dg2"])
    r = results.get("rotation")
    if r:
        add("random rotation (8.1)", "median de1", r["median_de1"], PAPER["rotation_de1"])
        add("random rotation (8.1)", "median de2", r["median_de2"], PAPER["rotation_de2"])
        add("random rotation (8.1)", "max abs(de)", r["max_abs_de"], None, "<= 1e-6",
            r["max_abs_de"] <= THRESHOLDS["rotation_abs_de"])
        add("random rotation (8.1)", "median d(area)/area", r["median_darea"], PAPER["rotation_darea"])
    rp = results.get("rotation_pixel")
    if rp:
        add("random rotation, square pixel in PSF", "median abs(de)", float(np.median(np.hypot(rp["de1"], rp["de2"]))),
            None)
    o = results.get("orig_rot")
    if o:
        add("original vs rotated (8.2.3)", "offset before correction", o["offset_observed"], "offset (Fig. 5)")
        add("original vs rotated (8.2.3)", "offset after correction", o["offset_corrected"], "on 1:1 (Fig. 5)",
            "smaller than before", bool(abs(o["offset_corrected"]) < abs(o["offset_observed"])))
    p = results.get("pd")
    if p:
        add("no pseudo-deconvolution (8.3)", "e_rms with / without",
            (p["e_rms_pd"], p["e_rms_nopd"]), (PAPER["pd_e_rms"], PAPER["nopd_e_rms"]), "without < with",
            bool(p["e_rms_nopd"] < p["e_rms_pd"]))
        add("no pseudo-deconvolution (8.3)", "e1 slope (without vs with)", p["e1_slope"],
            PAPER["nopd_e1_slope"], "< 1 (rounder)", bool(p["e1_slope"] < 1))
        add("no pseudo-deconvolution (8.3)", "R2 offset at R2 = 1/3", p["r2_offset_at_limit"],
            PAPER["nopd_r2_offset_at_limit"], "> 0 (larger)", bool(p["r2_offset_at_limit"] > 0))
    n = results.get("noise")
    if n:
        for kind in ("unwhitened", "whitened"):
            if kind in n:
                d = n[kind]
                for a in ("1", "2"):
                    add("sheared COSMOS noise (8.5)", f"dgamma{a}/gamma ({kind}, {d['n_used']} galaxies)",
                        f"{d[f'dgamma{a}_over_gamma']:.2e} +- {d[f'dgamma{a}_over_gamma_err']:.1e}",
                        PAPER["noise_dgamma_over_gamma"])
    for name, message in results.get("skipped", {}).items():  # a whole test that could not run
        rows.append({"test": STAGE_NAMES.get(name, name), "quantity": message.removeprefix(f"{NOT_RUN}: "),
                     "value": "-", "paper": None, "threshold": None, "passed": None, "not_run": NOT_RUN})
    return rows


def report_markdown(results, figures=()) -> str:
    """The Markdown report: one table of every number next to the paper's, then the figures."""
    lines = ["# shera-dask validation (paper section 8)", "",
             f"Catalogue: `{results.get('catalog')}`; {results.get('elapsed_s', float('nan')):.0f} s.", "",
             "| test | quantity | shera-dask | paper | threshold | pass |",
             "|---|---|---|---|---|---|"]
    for row in checks(results):
        paper = "-" if row["paper"] is None else format_number(row["paper"])
        thr = row["threshold"] or "-"
        ok = row.get("not_run") or {True: "yes", False: "**NO**", None: "-"}[row["passed"]]
        lines.append(f"| {row['test']} | {row['quantity']} | {format_number(row['value'])} | {paper} | {thr} | {ok} |")
    lines.append("")
    notes = {
        "fourier": "Fourier-space test: adaptive moments (converged to 1e-12) of |P(k)|^2 of the "
                   "pseudo-deconvolved image before/after g = {gamma}, {n} galaxies.",
        "rotation": "Rotation test: {n} galaxies, random angles, target {target} (no square pixel).",
        "orig_rot": "Original vs rotated: {n} galaxies with R2 > 1/3, SDSS PSF (e = {psf_e}).",
        "pd": "Pseudo-deconvolution: {n} galaxies measured in both, {n_resolved} with R2 > 1/3.",
    }
    for key, text in notes.items():
        if key in results and results[key]:
            r = results[key]
            lines.append("- " + text.format(**{k: (format_number(v, '.3f') if isinstance(v, complex) else v)
                                              for k, v in r.items() if not isinstance(v, np.ndarray)}))
    for name, msg in results.get("skipped", {}).items():
        lines.append(f"- {name}: {msg}")
    for name, msg in results.get("errors", {}).items():
        lines.append(f"- {name}: error: {msg}")
    lines.append("")
    for fig in figures:
        lines.append(f"![{pathlib.Path(fig).stem}]({pathlib.Path(fig).name})")
    return "\n".join(lines) + "\n"



def jsonable(obj):
    """``obj`` with its arrays as lists, complex numbers as ``[re, im]`` and numpy scalars as Python ones."""
    if isinstance(obj, dict):
        return {k: jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if isinstance(obj, complex):
        return [obj.real, obj.imag]
    if isinstance(obj, (np.floating, np.integer, np.bool_)):
        return obj.item()
    return obj

