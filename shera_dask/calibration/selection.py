"""Selection cuts (paper sections 9.1, 9.3) and reading the measurement Dataset's small variables.

:class:`Cuts`, :func:`selection_mask`, the estimate kinds (:data:`ESTIMATE_KINDS`,
:func:`estimate_kind`) and the paper's shear error :func:`sigma_gamma`; the checks a Dataset
must pass (:func:`check_dataset`, :func:`rotation_pair_problem`) and the helpers that load the
named per-image variables as numpy without touching the images.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
import xarray as xr

from ..errors import DataError, InputError

# xarray (with pandas, ~0.4 s to import) is imported where a Dataset is built: importing the
# package needs numpy only

#: PSF-corrected shape variables (and their diagnostics) used by the estimator
_SHAPE_VARS = ("e1_corr", "e2_corr", "R2", "sigma_e", "flag")
#: what an estimate can be: a distortion (responsivity ``S_sh``), a shear, or metacal's distortion
#: with its own response matrix per image
ESTIMATE_KINDS = ("distortion", "shear", "metacal")
#: the metacal estimator's per-image response ``R_ij = d e_i / d g_j`` (beside ``e1_corr, e2_corr``)
RESPONSE_VARS = ("R11", "R12", "R21", "R22")


@dataclasses.dataclass(frozen=True)
class Cuts:
    """Selection cuts of section 9 (``None`` switches a cut off).

    Each per-image cut must hold in *every* rotation of a pair (original and
    rotated); with ``all_shears`` a galaxy must pass in every shear set, so that
    the selection cannot depend on the applied shear (otherwise the selection
    is done per (galaxy, shear set)).

    Attributes
    ----------
    r2_min : float or None
        Resolution cut ``R2 > r2_min`` (paper: 1/3).
    sigma_gamma_max : float or None
        ``sigma_gamma = sigma_e / 2 < sigma_gamma_max`` (paper: 0.21, noisy runs).
    e_tot_max : float or None
        ``|e_corr| < e_tot_max`` (paper: 2).
    mag_min, mag_max : float or None
        Catalogue magnitude window ``mag_min <= mag < mag_max``.
    edge_ratio_max : float or None
        Largest edge pixel / largest pixel of the noiseless image must not exceed
        this (paper section 8.2.1: 0.01).
    measurement_flags : bool
        Reject images whose measurement ``flag`` is non-zero.
    galaxy_flags : bool
        Reject galaxies whose ``galaxy_flag`` is non-zero.
    all_shears : bool
        Require a galaxy to pass in all shear sets (default).
    """

    r2_min: float | None = 1.0 / 3.0
    sigma_gamma_max: float | None = 0.21
    e_tot_max: float | None = 2.0
    mag_min: float | None = None
    mag_max: float | None = None
    edge_ratio_max: float | None = 0.01
    measurement_flags: bool = True
    galaxy_flags: bool = True
    all_shears: bool = True

    @classmethod
    def noiseless(cls, **changes) -> "Cuts":
        """Cuts for noiseless runs: no sigma_gamma cut (the paper cuts on magnitude instead)."""
        return dataclasses.replace(cls(sigma_gamma_max=None), **changes)

    @classmethod
    def noisy(cls, **changes) -> "Cuts":
        """Cuts for noisy runs (section 9.3): R2, sigma_gamma < 0.21, e_tot < 2, flags."""
        return dataclasses.replace(cls(), **changes)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "Cuts":
        unknown = set(d) - {f.name for f in dataclasses.fields(cls)}
        if unknown:
            raise InputError(f"unknown selection cut(s) {sorted(unknown)}; known: "
                             f"{[f.name for f in dataclasses.fields(cls)]}")
        return cls(**d)


def shape_names(noisy: bool) -> dict[str, str]:
    suffix = "_noisy" if noisy else ""
    return {v: v + suffix for v in _SHAPE_VARS}


def check_dataset(ds, noisy: bool, kind: str = "distortion", pairs_only: bool = True) -> None:
    need = list(shape_names(noisy).values()) + ["weight"]
    if kind == "metacal":
        need += [v + ("_noisy" if noisy else "") for v in RESPONSE_VARS]
    missing = [v for v in need if v not in ds.variables]
    if missing:
        kind = "noisy" if noisy else "noiseless"
        raise DataError(f"measurement Dataset lacks {missing} needed for the {kind} calibration; "
                        f"it has {sorted(map(str, ds.data_vars))}")
    for dim in ("galaxy", "shear", "rotation"):
        if dim not in ds.dims:
            raise DataError(f"measurement Dataset has no {dim!r} dimension (dims: {dict(ds.sizes)})")
    if "g1" not in ds.variables or "g2" not in ds.variables:
        raise DataError("measurement Dataset lacks the shear coordinates g1, g2 (shear)")
    problem = rotation_pair_problem(np.asarray(ds["rotation"].values, float))
    if problem is not None and (pairs_only or ds.sizes["rotation"] != 2):
        raise DataError(problem)


def rotation_pair_problem(rotations) -> str | None:
    """Why ``rotations`` (degrees) are not the pair the paper's estimator needs, or None if they are.

    The estimator (section 9) averages each galaxy at a rotation r and r + 90 degrees, where the
    intrinsic distortion changes sign and cancels: two rotations 90 degrees apart (mod 180).  Any
    other pair leaves the intrinsic shapes in the mean (a [0, 45] run gave c1 = 4e-2).
    """
    rot = [float(r) for r in np.asarray(rotations, float).ravel()]
    if len(rot) == 2 and math.isclose(abs(rot[1] - rot[0]) % 180.0, 90.0, abs_tol=1e-9):
        return None
    shown = "[" + ", ".join(f"{r:g}" for r in rot) + "]"
    return ("the shear calibration needs each galaxy at two rotations 90 degrees apart (paper section 9: only "
            f"then do the intrinsic shapes cancel), e.g. rotations: [0, 90]; the rotations are {shown}")


def loaded_variables(ds, names):
    """The named variables (those present) as an in-memory Dataset; images are never touched."""
    present = [n for n in names if n in ds.variables]
    return ds[present].load()


def as_gsrn(da, noisy: bool) -> np.ndarray:
    """A per-image variable as numpy (galaxy, shear, rotation, realization); N = 1 without noise."""
    if noisy:
        return np.asarray(da.transpose("galaxy", "shear", "rotation", "realization").values)
    return np.asarray(da.transpose("galaxy", "shear", "rotation").values)[..., None]


def estimate_kind(ds, kind: str | None = None) -> str:
    """What ``e1_corr, e2_corr`` estimate: ``kind``, else the Dataset's ``estimate_kind``, else distortion."""
    kind = kind if kind is not None else ds.attrs.get("estimate_kind", "distortion")
    if kind not in ESTIMATE_KINDS:
        raise InputError(f"estimate kind must be one of {', '.join(ESTIMATE_KINDS)}, got {kind!r}")
    return kind


def sigma_gamma(sigma_e, kind: str = "distortion", response=None):
    """The paper's shear error ``sigma_gamma`` (section 9.3) of an estimate's per-component error.

    ``sigma_e`` is the error of the estimate itself: for a distortion (REGAUSS,
    BJ, LINEAR) ``sigma_gamma = sigma_e / 2``; a shear estimate's (KSB) is its
    shear error already.  For metacal the galaxy's shear estimate is ``g = R^-1 e``
    with its own response: the noise ``de`` of ``e`` gives ``dg = R^-1 de``, for
    the nearly diagonal R of a galaxy ``sigma_gamma = sigma_e / r`` with
    ``r = (R11 + R22) / 2`` (``response``, the image's own; infinite where
    ``r <= 0``).  The paper's ``sigma_e / 2`` is the same rule with the distortion's
    response ``de/dg = 2`` of a round galaxy.
    """
    if kind == "metacal":
        if response is None:
            raise InputError("the metacal sigma_gamma needs the response (R11 + R22) / 2")
        with np.errstate(divide="ignore", invalid="ignore"):
            out = sigma_e / response
        if hasattr(out, "where"):           # xarray: keep the dims
            return out.where(response > 0, np.inf)
        return np.where(np.asarray(response) > 0, out, np.inf)
    return sigma_e / 2.0 if kind == "distortion" else sigma_e


def selection_mask(ds, cuts: Cuts | None = None, *, noisy: bool = False, kind: str | None = None):
    """Which (galaxy, shear set[, realization]) pairs pass the selection.

    Parameters
    ----------
    ds : xarray.Dataset
        Measurement Dataset (store layout).
    cuts : Cuts, optional
        Default :meth:`Cuts.noiseless` or :meth:`Cuts.noisy`.
    noisy : bool
        Select on the ``*_noisy`` measurements (then the mask has a
        ``realization`` dimension).
    kind : {"distortion", "shear", "metacal"}, optional
        What the estimate is (default :func:`estimate_kind`): the sigma_gamma cut
        is ``sigma_e / 2 < sigma_gamma_max`` for distortions, ``sigma_e <
        sigma_gamma_max`` for shears and ``sigma_e / ((R11 + R22) / 2)`` for
        metacal (:func:`sigma_gamma`), whose images must also have a finite response.

    Returns
    -------
    xarray.DataArray of bool, dims (galaxy, shear) or (galaxy, shear, realization)
    """
    cuts = cuts or (Cuts.noisy() if noisy else Cuts.noiseless())
    kind = estimate_kind(ds, kind)
    check_dataset(ds, noisy, kind)
    names = shape_names(noisy)
    response = [v + ("_noisy" if noisy else "") for v in RESPONSE_VARS] if kind == "metacal" else []
    small = loaded_variables(ds, [*names.values(), *response, "mag", "galaxy_flag", "edge_ratio", "completed"])
    e1 = small[names["e1_corr"]]
    e2 = small[names["e2_corr"]]
    ok = np.isfinite(e1) & np.isfinite(e2)
    for v in response:
        ok &= np.isfinite(small[v])
    if cuts.r2_min is not None:
        ok &= small[names["R2"]] > cuts.r2_min
    if cuts.sigma_gamma_max is not None:
        trace = 0.5 * (small[response[0]] + small[response[3]]) if response else None
        ok &= sigma_gamma(small[names["sigma_e"]], kind, trace) < cuts.sigma_gamma_max
    if cuts.e_tot_max is not None:
        ok &= np.hypot(e1, e2) < cuts.e_tot_max
    if cuts.measurement_flags:
        ok &= small[names["flag"]] == 0
    if cuts.edge_ratio_max is not None and "edge_ratio" in small:
        ok &= ~(small["edge_ratio"] > cuts.edge_ratio_max)
    ok = ok.all("rotation")
    if cuts.all_shears:
        ok = ok.all("shear").broadcast_like(ok)
    per_galaxy = xr.ones_like(small["galaxy"], dtype=bool)
    if "completed" in small:  # galaxies of unfinished batches have no measurements
        per_galaxy &= small["completed"].astype(bool)
    if cuts.galaxy_flags and "galaxy_flag" in small:
        per_galaxy &= small["galaxy_flag"] == 0
    if "mag" in small:
        if cuts.mag_min is not None:
            per_galaxy &= small["mag"] >= cuts.mag_min
        if cuts.mag_max is not None:
            per_galaxy &= small["mag"] < cuts.mag_max
    elif cuts.mag_min is not None or cuts.mag_max is not None:
        raise DataError("a magnitude cut was asked for but the Dataset has no 'mag' variable")
    ok = ok & per_galaxy
    dims = ("galaxy", "shear", "realization") if noisy else ("galaxy", "shear")
    return ok.transpose(*dims).rename("selected")
