"""The defaults of a run configuration: the deep ground-based survey and the paper's shear set."""

from __future__ import annotations

import math


def default_shears() -> tuple[tuple[float, float], ...]:
    """The 14 default (g1, g2) shear pairs, all with ``|g| <= 0.05``.

    Eight pairs of ``|g| = 0.05`` at position angles ``2 phi = 0, 45, ..., 315``
    degrees and six of ``|g| = 0.025`` at ``2 phi = 30, 90, ..., 330`` degrees:
    both components take both signs and several amplitudes, and each set sums
    to zero, so a fitted additive bias ``c`` is not confounded with ``m``.
    The paper (section 9) used 14 pairs without listing them.

    Returns
    -------
    tuple of 14 (g1, g2) tuples, rounded to 1e-6.
    """
    pairs = []
    for amplitude, start, n in ((0.05, 0.0, 8), (0.025, 30.0, 6)):
        for k in range(n):
            angle = math.radians(start + k * 360.0 / n)
            pairs.append((round(amplitude * math.cos(angle), 6), round(amplitude * math.sin(angle), 6)))
    return tuple((g1 + 0.0, g2 + 0.0) for g1, g2 in pairs)  # + 0.0: no negative zeros


#: the default target: a deep ground-based survey (LSST/HSC-like i-band coadd).
#: Kolmogorov seeing of FWHM 0.7" (LSST-like) sampled at 0.2" pixels.  The kernel's
#: band-limit bound (largest pixel error / flux from the frequencies where the division
#: by the COSMOS filter is not undone) is at most 1e-10 for the 107 bundled galaxies
#: and the 14 default shears (tolerance 1e-7), and against GalSim truth with real Tiny
#: Tim PSFs the images agree to |de| < 3e-6.  Counts are in arbitrary coadd
#: units with a zeropoint of 30 (a galaxy of i = 30 gives one count); white sky
#: noise of variance 0.52 counts^2 per pixel puts the 5-sigma point-source depth at
#: i = 26.8: F_5 = 10**(-0.4 (26.8 - 30)) = 19.05 counts and, for optimal
#: (PSF-weighted) photometry, sigma_F^2 = sigma_pix^2 * 4 pi sigma_psf^2 with
#: sigma_psf = 0.7 / 2.355 / 0.2 = 1.486 pixels, so sigma_pix^2 = (19.05/5)^2 / 27.76.
#: stamp_size 41: the section 4.1 rule L = 11 sqrt((1.5 r_half)^2 + (FWHM/2.35)^2)
#: applied to the bundled sample gives a median of 25 and a 90th percentile of 35
#: target pixels; 41 covers 95% of the galaxies (the others get STAMP_TOO_SMALL).
DEEP_TARGET = {
    "psf": {"kind": "kolmogorov", "fwhm": 0.7, "scale": 0.2},
    "zeropoint": 30.0,
    "mag_offset": -0.03,
    "stamp_size": 41,
}


#: the default noise: the deep survey's sky (see DEEP_TARGET), one realisation per image
DEEP_NOISE = {"kind": "white", "variance": 0.52, "realizations": 1}
#: the default run seed
DEFAULT_SEED = 20121


#: prefix of a path inside the package data (``bundled:shera/<file>.fits``)
BUNDLED_PREFIX = "bundled:"
#: the default output store
DEFAULT_OUT = "shera-run.zarr"


#: values of ``store.images``: the images a run's store keeps (measurements are always kept)
STORE_IMAGES = ("all", "noiseless", "none")


#: the automatic batch size (RunConfig.batch_size_for): about this many tasks, within these bounds
AUTO_BATCHES = 16
AUTO_BATCH_MIN = 4
AUTO_BATCH_MAX = 64
