"""Random streams: every draw of a run comes from one key ``(seed, IDENT, stream, slot)``.

A run's randomness is a function of its seed and each galaxy's catalogue IDENT
only, never of how galaxies are grouped into batches or workers, so the same
seed gives bit-identical stores whatever the cluster.  Each draw uses
``numpy.random.SeedSequence((seed, IDENT, stream, slot))`` through
:func:`rng_for`.  ``stream`` is either a variant of the galaxy (the flat
shear x rotation index of :func:`variant_index`, for the image noise) or one of
the sentinels below, all above any variant index; ``slot`` is the realisation,
image or parameter index within the stream.

Every stream id is defined here and nowhere else (a test checks that they are
distinct).  Changing one changes the results of the runs that use it: bump the
store's results revision with it.
"""

from __future__ import annotations

import numpy as np

from .errors import InputError

__all__ = ["rng_for", "variant_index", "NOISE_STAMP_STREAM", "NOISE_STAMP_STREAMS", "PSF_STREAM",
           "NOISE_LEVEL_STREAM", "POSITION_STREAM", "WCS_STREAM", "METACAL_NOISE_STREAM", "PADDING_STREAM",
           "STREAMS"]

#: the pure-noise input stamps of the paper's section 8.5 noise test: ``NOISE_STAMP_STREAM`` for the
#: stamps themselves, ``NOISE_STAMP_STREAM + 1 + r`` for the output noise of rotation index ``r``
NOISE_STAMP_STREAM = 2 ** 31 + 1
#: how many ids the noise test reserves from :data:`NOISE_STAMP_STREAM` on (rotation indices 0-13)
NOISE_STAMP_STREAMS = 15
#: per-galaxy parameters of a target-PSF population (slot: index in (fwhm, g1, g2, beta))
PSF_STREAM = 2 ** 31 + 16
#: per-galaxy noise levels drawn from a distribution (slot: index in (variance, sky))
NOISE_LEVEL_STREAM = 2 ** 31 + 17
#: per-galaxy positions on a PSF model's chip (slot 0: x, 1: y)
POSITION_STREAM = 2 ** 31 + 18
#: per-galaxy local WCS entries (slot: index in (dudx, dudy, dvdx, dvdy))
WCS_STREAM = 2 ** 31 + 19
#: metacal's fixnoise fields (slot: the image's flat index in the measured stack).  It was
#: ``2**31 + 18`` before results revision 5, the same key as :data:`POSITION_STREAM`.
METACAL_NOISE_STREAM = 2 ** 31 + 20
#: the noise that pads a galaxy's input stamp before the kernel (slot 0)
PADDING_STREAM = 2 ** 32 - 1

#: name -> id of every sentinel stream (the noise test's range counted by its first id)
STREAMS = {
    "NOISE_STAMP_STREAM": NOISE_STAMP_STREAM,
    "PSF_STREAM": PSF_STREAM,
    "NOISE_LEVEL_STREAM": NOISE_LEVEL_STREAM,
    "POSITION_STREAM": POSITION_STREAM,
    "WCS_STREAM": WCS_STREAM,
    "METACAL_NOISE_STREAM": METACAL_NOISE_STREAM,
    "PADDING_STREAM": PADDING_STREAM,
}


def rng_for(seed: int, galaxy_id: int, stream: int, slot: int) -> np.random.Generator:
    """The random generator of one (run seed, galaxy, stream, slot).

    Parameters
    ----------
    seed : int
        Run seed (>= 0).
    galaxy_id : int
        Catalogue IDENT (int64, >= 0).
    stream : int
        A variant of the galaxy, ``shear * n_rotations + rotation`` (:func:`variant_index`),
        for its image noise; or one of this module's sentinel streams.
    slot : int
        Noise realisation, image or parameter index within the stream (>= 0).

    Returns
    -------
    numpy.random.Generator
        PCG64 seeded by ``SeedSequence((seed, galaxy_id, stream, slot))``.
    """
    key = []
    for name, v in (("seed", seed), ("galaxy_id", galaxy_id), ("stream", stream), ("slot", slot)):
        iv = int(v)
        if iv != v or iv < 0:
            raise InputError(f"rng_for: {name} must be a non-negative integer, got {v!r}")
        key.append(iv)
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence(tuple(key))))


def variant_index(shear: int, rotation: int, n_rotations: int) -> int:
    """Flat variant index of (shear index, rotation index): ``shear * n_rotations + rotation``."""
    return int(shear) * int(n_rotations) + int(rotation)
