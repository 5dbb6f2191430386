"""Seeded noise realisations of a galaxy's noiseless output images (paper section 10).

:func:`noise_realizations` draws every kind of :data:`~shera_dask.noise.kinds.NOISE_KINDS`
(white, sky, Poisson; with ``noise.whiten`` / ``noise.symmetrize`` the background is the
whitening / symmetrizing field of :mod:`shera_dask.noise.shaping`).  Every stream is
``rng_for(seed, galaxy, variant, realization)`` (:mod:`shera_dask.streams`), so the numbers
do not depend on batching or worker count.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from ..errors import InputError
from ..streams import rng_for, variant_index
from .shaping import (
    symmetrization_shortfall,
    symmetrizing_noise,
    whitening_noise,
    whitening_shortfall,
)

if TYPE_CHECKING:  # the type of an argument only: the configuration layer sits above this package
    from ..config.noise import NoiseConfig

__all__ = ["noise_realizations"]


def noise_realizations(images, config: NoiseConfig, *, seed: int, galaxy_id: int,
                       propagated_power=None) -> np.ndarray:
    """Noisy copies of one galaxy's noiseless images.

    Parameters
    ----------
    images : ndarray (S, R, ny, nx)
        Noiseless images in output counts (shear x rotation variants).
    config : NoiseConfig
    seed, galaxy_id : int
        Run seed and catalogue IDENT; realisation ``n`` of variant ``(s, r)``
        uses ``rng_for(seed, galaxy_id, s*R + r, n)`` (with ``config.paired``
        ``rng_for(seed, galaxy_id, r, n)`` for every shear set ``s``), so the
        result does not depend on how galaxies are batched or on which worker
        runs them.
    propagated_power : ndarray (S, R, ny, nx//2+1), optional
        Expected output power of the input's own (COSMOS) noise, from
        :func:`propagated_noise_power` (needed, and only used, when
        ``config.whiten`` or ``config.symmetrize``): the background noise added
        is then the whitening field that tops it up to ``config.pixel_variance``
        (or the symmetrizing field, :func:`symmetrizing_noise`) instead of white
        noise of that variance.  Images must be square for both.

    Returns
    -------
    ndarray (S, R, N, ny, nx) float64
        ``N = config.realizations``; with ``kind="none"`` these are copies of
        the noiseless images.

    Notes
    -----
    ``kind="poisson"``: counts ``Poisson(gain * max(image + sky, 0)) / gain - sky``
    plus Gaussian dark noise; negative expected counts (kernel ringing) are
    clipped to zero in the Poisson rate.  With whitening (or symmetrization), the
    object part stays Poisson (``Poisson(gain*max(image,0))/gain``) and the
    background (sky/gain + dark) is the Gaussian whitening (symmetrizing) field,
    a large-count approximation of the sky's Poisson noise.
    """
    images = np.asarray(images, dtype=np.float64)
    if images.ndim != 4:
        raise InputError(f"noise_realizations: images must be (S, R, ny, nx), got shape {images.shape}")
    S, R, ny, nx = images.shape
    N = config.realizations
    out = np.repeat(images[:, :, None], N, axis=2)
    if config.kind == "none":
        return out
    shaped = config.whiten or bool(config.symmetrize)
    if shaped:
        if propagated_power is None:
            raise InputError("noise_realizations: whitening and symmetrization need the propagated noise power")
        propagated_power = np.asarray(propagated_power, dtype=np.float64)
        if propagated_power.shape != (S, R, ny, nx // 2 + 1) or ny != nx:
            raise InputError(
                f"noise_realizations: propagated_power shape {propagated_power.shape} does not match "
                f"square images {images.shape} (expected {(S, R, ny, nx // 2 + 1)})")
        if config.on_shortfall == "raise" and config.whiten:
            whitening_shortfall(propagated_power, config.pixel_variance, check=True)
        elif config.on_shortfall == "raise":
            symmetrization_shortfall(propagated_power, config.symmetrize, config.pixel_variance, check=True)
    sigma = math.sqrt(config.pixel_variance)
    dark = math.sqrt(config.dark_variance)
    for s in range(S):
        for r in range(R):
            for n in range(N):
                # paired noise: every shear set draws the same numbers as shear set 0
                rng = rng_for(seed, galaxy_id, variant_index(0 if config.paired else s, r, R), n)
                img = images[s, r]
                if shaped:
                    if config.whiten:
                        background = whitening_noise(propagated_power[s, r], config.pixel_variance, rng,
                                                     on_shortfall="flag")
                    else:
                        background = symmetrizing_noise(propagated_power[s, r], config.symmetrize,
                                                        config.pixel_variance, rng, on_shortfall="flag")
                    if config.kind == "poisson":
                        lam = config.gain * np.clip(img, 0.0, None)
                        out[s, r, n] = rng.poisson(lam) / config.gain + background
                    else:
                        out[s, r, n] = img + background
                elif config.kind in ("white", "sky"):
                    out[s, r, n] = img + sigma * rng.standard_normal((ny, nx))
                else:  # poisson
                    lam = config.gain * np.clip(img + config.sky, 0.0, None)
                    noisy = rng.poisson(lam) / config.gain - config.sky
                    if dark:
                        noisy = noisy + dark * rng.standard_normal((ny, nx))
                    out[s, r, n] = noisy
    return out
