"""The selection and the sample size in words, for ``shera-dask fit`` and the run summary.

:func:`describe_cuts`, :func:`selection_in_words`, :func:`cut_counts` (galaxies left after each
cut, in the order the cuts are described) with :func:`cut_counts_in_words`, and
:func:`sample_size_note` with :data:`MIN_CALIBRATION_GALAXIES`.
"""

from __future__ import annotations

import dataclasses

from .selection import (
    RESPONSE_VARS,
    Cuts,
    check_dataset,
    estimate_kind,
    loaded_variables,
    selection_mask,
    shape_names,
)

#: fewer galaxies than this make a fit a demonstration, not a calibration statement: with
#: e_rms ~ 0.4 and 14 shears of |g| <= 0.05 the statistical error of m is then above ~0.5%
#: (the paper's 17,706 galaxies give ~0.1%)
MIN_CALIBRATION_GALAXIES = 100


#: (Cuts field, words) of each cut, in the order they are applied
_CUT_WORDS = (("galaxy_flags", "without a galaxy flag"), ("measurement_flags", "measured without a flag"),
              ("edge_ratio_max", "edge/peak flux <= {:g}"), ("r2_min", "resolution R2 > {:.3g}"),
              ("sigma_gamma_max", "sigma_gamma < {:g}"), ("e_tot_max", "|e| < {:g}"),
              ("mag_min", "mag >= {:g}"), ("mag_max", "mag < {:g}"))
#: the sigma_gamma cut in words, per estimate kind (section 9.3: sigma_gamma = sigma_e / 2 for distortions)
_SIGMA_GAMMA_WORDS = {"distortion": "sigma_gamma = sigma_e/2 < {:g}", "shear": "sigma_g = sigma_e < {:g}",
                      "metacal": "sigma_gamma = sigma_e/R < {:g} (R = (R11 + R22)/2 of the image)"}


def _cut_words(cuts: Cuts, kind: str = "distortion") -> list[tuple[str, dict]]:
    """(words, the cut's field value) of every active cut, in the order they are applied."""
    steps = []
    for name, words in _CUT_WORDS:
        value = getattr(cuts, name)
        if name == "sigma_gamma_max":
            words = _SIGMA_GAMMA_WORDS[kind]
        if value is not None and value is not False:
            steps.append((words.format(value), {name: value}))
    return steps


def describe_cuts(cuts: Cuts, kind: str = "distortion") -> str:
    """The selection in words, e.g. ``resolution R2 > 0.333, |e| < 2, ..., in every shear set``."""
    words = [w for w, _ in _cut_words(cuts, kind)]
    words.append("in every shear set" if cuts.all_shears else "per shear set")
    return ", ".join(words)


def selection_in_words(cuts: Cuts) -> str:
    """What the shear-set rule of the selection does to selection bias, in words."""
    if cuts.all_shears:
        return ("every shear set must pass (a galaxy is kept or dropped in all of them): the selection "
                "cannot depend on the applied shear, so there is no selection bias by construction; "
                "--selection per-shear measures it")
    return ("each shear set selects its own galaxies (the paper's way): m includes the selection bias, "
            "reported as m_selection = this m minus the every-shear-set m")


def cut_counts(ds, cuts: Cuts | None = None, *, noisy: bool = False, kind: str | None = None
               ) -> list[tuple[str, int]]:
    """Galaxies left after each cut, applied one after the other.

    Returns
    -------
    list of (words, count): first ``("measured", n)`` (completed galaxies with
    finite shapes), then one entry per active cut of ``cuts`` in the order of
    :func:`_cut_words`; the last count is the number of galaxies fitted.
    """
    cuts = cuts or (Cuts.noisy() if noisy else Cuts.noiseless())
    kind = estimate_kind(ds, kind)
    none = Cuts(r2_min=None, sigma_gamma_max=None, e_tot_max=None, edge_ratio_max=None,
                measurement_flags=False, galaxy_flags=False, all_shears=cuts.all_shears)
    dims = ("shear", "realization") if noisy else ("shear",)
    check_dataset(ds, noisy, kind)
    response = [v + ("_noisy" if noisy else "") for v in RESPONSE_VARS] if kind == "metacal" else []
    ds = loaded_variables(ds, [*shape_names(noisy).values(), *response, "weight", "g1", "g2", "mag", "galaxy_flag",
                      "edge_ratio", "completed"])  # read once, not once per cut

    def count(c):
        return int(selection_mask(ds, c, noisy=noisy, kind=kind).any(dims).sum())

    out = [("with shapes", count(none))]
    active: dict = {}
    for words, fields_ in _cut_words(cuts, kind):
        active.update(fields_)
        out.append((words, count(dataclasses.replace(none, **active))))
    return out


def cut_counts_in_words(counts: list[tuple[str, int]]) -> str:
    """``107 galaxies with shapes; 105 without a galaxy flag; ...`` from :func:`cut_counts`."""
    return "; ".join(f"{n} {words}" if i else f"{n} galaxies {words}" for i, (words, n) in enumerate(counts))


def sample_size_note(n_galaxies: int) -> str | None:
    """A warning line when a fit rests on too few galaxies to be a calibration statement, else None."""
    if n_galaxies >= MIN_CALIBRATION_GALAXIES:
        return None
    count = "1 galaxy" if n_galaxies == 1 else f"{n_galaxies} galaxies"
    return (f"{count} is too small a sample to be a calibration statement (it shows that the "
            f"pipeline runs; fit at least {MIN_CALIBRATION_GALAXIES}: a larger catalogue, e.g. GalSim's COSMOS "
            "sample from `galsim_download_cosmos -s 25.2` run with `catalog: "
            "COSMOS_25.2_training_sample/real_galaxy_catalog_25.2.fits` (README: A real calibration), or a "
            "resolution cut that suits the target PSF)")
