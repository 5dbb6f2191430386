"""What a run reports: its summary (counts, times, disk use) and the calibration it fits at the end."""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import zarr

from .. import calibration
from ..calibration import (
    Cuts,
    cut_counts,
    cut_counts_in_words,
    describe_cuts,
    sample_size_note,
)
from ..cluster import dashboard_link
from ..config import RunConfig
from ..errors import (
    SheraError,
    command_line,
)
from ..measurement.flags import FLAGS
from ..results import estimator_view
from ..store import measurement_group, open_results
from .batch import GALAXY_FLAGS, NOT_SIMULATED


@dataclass
class RunSummary:
    """What a run did; ``str(summary)`` is the text the command line prints.

    Attributes
    ----------
    store : str
        Path of the Zarr store.
    n_galaxies, n_batches : int
        Size of the run.
    n_computed, n_skipped : int
        Batches computed now / found complete (``resume``).
    n_flagged : int
        Galaxies with a non-zero ``galaxy_flag``.
    flag_counts : dict
        Galaxies per :data:`GALAXY_FLAGS` bit.
    n_images : int
        Images per galaxy (noiseless + noisy).
    seconds : float
        Wall-clock time of the run (planning to consolidation).
    dashboard : str or None
        Dask dashboard address.
    errors : list of (ident, message)
        Galaxies that failed in this invocation.
    calibration : object or None
        Result of :func:`shera_dask.calibration.fit_shear_bias` of the noiseless
        measurements (default cuts, the paper's weights) when available.
    calibration_error : str or None
        Why the calibration could not be computed.
    calibration_noisy : object or None
        The noisy fit (default noisy cuts) with its bias budget, for runs with noise.
    calibration_noisy_error : str or None
        Why the noisy fit could not be computed.
    calibration_metacal : object or None
        The noiseless fit of the run's metacal estimator (``g_hat = <R>^-1 <e>``), when it has
        one besides its first estimator.
    calibration_metacal_error : str or None
        Why that fit could not be computed.
    estimator_notes : list of str
        What the run's plugins did against their contract (docs/estimators.md), each line once.
    failed_estimators : list of str
        The run's estimators that failed on every image (all flagged ``ESTIMATOR_ERROR``):
        ``shera-dask run`` exits 1 after writing the store.
    store_bytes : int
        Size of the store's files on disk.
    timings : dict
        Seconds spent in ``plan`` (inputs, layout and the store's attributes), ``start``
        (whatever the start of :func:`run`'s own cluster and the workers' warm-up, their
        first-run compilation included, take beyond the planning they overlap with, and the
        store's creation), ``compute`` (the batches: the time the progress bar shows),
        ``finalize`` and ``calibration``; they add up to ``seconds``.
    """

    store: str
    n_galaxies: int
    n_batches: int
    n_computed: int
    n_skipped: int
    n_flagged: int
    flag_counts: dict
    n_images: int
    seconds: float
    dashboard: str | None = None
    errors: list = field(default_factory=list)
    calibration: object = None
    calibration_error: str | None = None
    timings: dict = field(default_factory=dict)
    store_bytes: int = 0
    cut_counts: list | None = None
    calibration_noisy: object = None
    calibration_noisy_error: str | None = None
    calibration_metacal: object = None
    calibration_metacal_error: str | None = None
    estimator_notes: list = field(default_factory=list)
    failed_estimators: list = field(default_factory=list)

    def __str__(self) -> str:
        lines = [
            f"shera-dask run: {self.n_galaxies} galaxies x {self.n_images} images in {self.seconds:.1f} s "
            f"({self.n_computed} batches computed, {self.n_skipped} already complete)",
            f"  flagged galaxies: {self.n_flagged}"
            + (" (" + ", ".join(f"{k.lower()} {v}" for k, v in self.flag_counts.items() if v) + ")"
               if self.n_flagged else ""),
            f"  store: {self.store} ({self.store_bytes / 1e6:.1f} MB on disk, "
            f"{self.store_bytes / max(self.n_galaxies, 1) / 1e3:.1f} kB per galaxy)",
            "  open it: " + command_line("python", "-c",
                                         f"import xarray as xr; ds = xr.open_zarr({json.dumps(str(self.store))}); print(ds)"),
        ]
        if self.timings:  # the progress bar times the batches alone; the total above is all of these
            t = self.timings
            lines.append(f"  time: {t['plan']:.1f} s planning, {t['start']:.1f} s starting the cluster and warming "
                         f"up its workers (beyond the planning), {t['compute']:.1f} s computing the batches (the "
                         f"progress bar's time), {t['finalize'] + t['calibration']:.1f} s finalizing and calibrating")
        for ident, message in self.errors[:5]:
            lines.append(f"  galaxy {ident}: {message}")
        if len(self.errors) > 5:
            lines.append(f"  ... and {len(self.errors) - 5} more galaxy errors")
        for note in self.estimator_notes:  # each once, however many workers met it
            lines.append(f"  {note}")
        for name in self.failed_estimators:
            lines.append(f"  FAILED: estimator {name!r} failed on every image (all flagged ESTIMATOR_ERROR; "
                         "the store is written, the command exits 1)")
        if self.calibration is not None:
            lines.append(f"  shear calibration (noiseless; {_fit_words(self.calibration)}):")
            lines.extend("    " + line for line in calibration_table(self.calibration).splitlines())
        elif self.calibration_error:
            lines.append(f"  shear calibration not computed: {self.calibration_error}")
        if self.calibration_noisy is not None:
            lines.append(f"  shear calibration (noisy; {_fit_words(self.calibration_noisy)}):")
            lines.extend("    " + line for line in calibration_table(self.calibration_noisy).splitlines())
        elif self.calibration_noisy_error:
            lines.append(f"  noisy shear calibration not computed: {self.calibration_noisy_error}")
        if self.calibration_metacal is not None:
            lines.append(f"  shear calibration of metacal (noiseless, g_hat = <R>^-1 <e>; "
                         f"{_fit_words(self.calibration_metacal)}):")
            lines.extend("    " + line for line in calibration_table(self.calibration_metacal).splitlines())
        elif self.calibration_metacal_error:
            lines.append(f"  metacal shear calibration not computed: {self.calibration_metacal_error}")
        if self.cut_counts and (self.calibration is not None or self.calibration_error):
            lines.append(f"  selection: {cut_counts_in_words(self.cut_counts)}")
            note = sample_size_note(self.cut_counts[-1][1])
            if note:
                lines.append(f"  NOTE: {note}")
        return "\n".join(lines)


def _fit_words(result) -> str:
    """The cuts and weights of a fit, in words (as applied)."""
    try:
        kind = result.attrs.get("estimate_kind", "distortion")
        cuts = describe_cuts(Cuts.from_dict(json.loads(result.attrs["cuts"])), kind)
    except Exception:  # noqa: BLE001 - a result without attributes is shown without them
        return "default cuts"
    rms = "g_rms" if kind == "shear" else "e_rms"
    weights = (f"w_COSMOS/(sigma_e^2 + {rms}^2)" if int(result.attrs.get("noisy", 0))
               else f"w_COSMOS/{rms}^2")
    return f"cuts {cuts}; weights {weights}"


def calibration_table(result) -> str:
    try:
        m = {k: float(result[k]) for k in ("m1", "m2", "c1", "c2", "m1_err", "m2_err", "c1_err", "c2_err")}
        n = int(result["n_galaxies"])
    except Exception:  # noqa: BLE001 - an unexpected result type is shown as it is
        return str(result)
    text = (f"m1 = {m['m1']:+.2e} +- {m['m1_err']:.1e}   c1 = {m['c1']:+.2e} +- {m['c1_err']:.1e}\n"
            f"m2 = {m['m2']:+.2e} +- {m['m2_err']:.1e}   c2 = {m['c2']:+.2e} +- {m['c2_err']:.1e}\n")
    alpha = {k: float(result[k]) for k in ("alpha1", "alpha2", "alpha1_err", "alpha2_err") if k in result}
    if len(alpha) == 4 and np.isfinite([alpha["alpha1"], alpha["alpha2"]]).any():  # per-galaxy PSFs
        text += (f"alpha1 = {alpha['alpha1']:+.3e} +- {alpha['alpha1_err']:.1e}   "
                 f"alpha2 = {alpha['alpha2']:+.3e} +- {alpha['alpha2_err']:.1e}   (PSF leakage)\n")
    if "dm1_noise" in result:  # the noisy fit's bias budget
        b = {k: float(result[k]) for k in ("dm1_noise", "dm2_noise", "dm1_noise_err", "dm2_noise_err",
                                           "m1_responsivity", "m2_responsivity")}
        text += (f"noise bias (noisy m minus noiseless m, same galaxies): dm1 = {b['dm1_noise']:+.2e} +- "
                 f"{b['dm1_noise_err']:.1e}, dm2 = {b['dm2_noise']:+.2e} +- {b['dm2_noise_err']:.1e}; from the "
                 f"responsivity {b['m1_responsivity']:+.2e}, {b['m2_responsivity']:+.2e}\n")
    return text + f"({n} galaxies)"


def summarise_run(config, store_path, layout, batches, todo, tables, dashboard, t0, t_plan, t_ready, t_compute,
               t_finalize):
    ds = open_results(store_path)
    flags = np.asarray(ds["galaxy_flag"].values)
    nr = layout.realizations
    summary = RunSummary(
        store=store_path,
        n_galaxies=layout.n_galaxies,
        n_batches=len(batches),
        n_computed=len(todo),
        n_skipped=len(batches) - len(todo),
        n_flagged=int(np.count_nonzero(flags)),
        flag_counts={name: int(np.count_nonzero(flags & bit)) for name, bit in GALAXY_FLAGS.items()},
        n_images=len(config.shears) * len(config.rotations) * (1 + nr),
        seconds=0.0,
        dashboard=dashboard,
        errors=[e for t in tables for e in t["errors"]],
        estimator_notes=list(dict.fromkeys(p for t in tables for p in t.get("problems", ()))),
        failed_estimators=_failed_estimators(store_path, config),
    )
    summary.calibration, summary.calibration_error = _calibrate(ds, config)
    if nr and summary.calibration is not None:
        summary.calibration_noisy, summary.calibration_noisy_error = _calibrate(ds, config, noisy=True)
    summary.calibration_metacal, summary.calibration_metacal_error = _calibrate_metacal(ds, config)
    if summary.calibration is not None or summary.calibration_error:
        summary.cut_counts = _cut_counts(ds)
    summary.seconds = time.perf_counter() - t0
    summary.store_bytes = _disk_usage(store_path)
    summary.timings = {"plan": t_plan - t0, "start": t_ready - t_plan, "compute": t_compute - t_ready,
                       "finalize": t_finalize - t_compute,
                       "calibration": t0 + summary.seconds - t_finalize}
    return summary


def _failed_estimators(store_path, config: RunConfig) -> list:
    """The run's estimators that failed on every image (:func:`failed_everywhere`)."""
    return [est.name for est in config.estimators()
            if (Path(store_path) / measurement_group(est.name) / "flag").is_dir()
            and failed_everywhere(store_path, est.name)]


def _disk_usage(path) -> int:
    """Bytes of the files under ``path``."""
    return sum(os.path.getsize(os.path.join(d, f)) for d, _, files in os.walk(path) for f in files)


def dashboard_of(client):
    try:
        return dashboard_link(client)
    except Exception:  # noqa: BLE001 - the dashboard is a convenience
        return None


def _cut_counts(ds, kind: str = "distortion"):
    """Galaxies left after each default cut (:func:`shera_dask.calibration.cut_counts`), or None."""
    try:
        return cut_counts(ds, kind=kind)
    except SheraError:
        return None


def _calibrate(ds, config: RunConfig, noisy: bool = False, estimator=None):
    """m/c fit of the noiseless (or noisy) measurements of the run's first estimator (or ``estimator``),
    default cuts; a metacal estimator's from its store group, which holds its response."""
    problem = calibration.rotation_pair_problem(config.rotations)
    if problem is not None:
        return None, problem
    try:
        est = estimator if estimator is not None else config.estimators()[0]
        kind = est.kind
    except SheraError:
        kind = "distortion"
    try:
        if kind == "metacal":
            ds = estimator_view(ds, Path(config.out).expanduser().resolve(), est.name)
        return calibration.fit_shear_bias(ds, noisy=noisy, kind=kind), None
    except SheraError as exc:
        return None, str(exc)


def _calibrate_metacal(ds, config: RunConfig):
    """The noiseless fit of the run's first metacal estimator when it is not the run's first (else none)."""
    try:
        others = [e for e in config.estimators()[1:] if e.kind == "metacal"]
    except SheraError:
        return None, None
    return _calibrate(ds, config, estimator=others[0]) if others else (None, None)


def failed_everywhere(store_path, name: str) -> bool:
    """Whether the estimator ``name`` failed on every image it was given (flag ``ESTIMATOR_ERROR``,
    noiseless and noisy) in the store's group ``measurements/<name>``; False if it measured none."""
    group = zarr.open_group(str(store_path), path=measurement_group(name), mode="r")
    flags = [np.asarray(group[key][...]).ravel() for key in ("flag", "flag_noisy") if key in group]
    flags = np.concatenate(flags) if flags else np.zeros(0, np.uint32)
    measured = flags[(flags & NOT_SIMULATED) == 0]
    return bool(measured.size) and bool(np.all(measured & FLAGS["ESTIMATOR_ERROR"]))
