"""GalSim-rendered reference images for the kernel tests (galsim is a test dependency only).

The reference ("truth") of a simulated ground image is the GalSim profile
``Convolve(galaxy.rotate(theta).shear(g), target_psf, Pixel(p_T))`` sampled
on the periodic N x N target grid.  It is rendered from GalSim's own
analytic Fourier transform (``drawKImage``) at the grid frequencies and all
their aliases, then folded and inverse-transformed: this gives the sampled
image with the flux of the whole profile and no real-space wrapping or
truncation error, whereas ``drawImage`` on a finite stamp misses the
r^(-11/3) wings of a Kolmogorov PSF at the 1e-4 level of the flux.
"""

from __future__ import annotations

import numpy as np

import galsim

PIXEL_SCALE = 0.03
#: high-resolution stamp side (pixels) of GalSim-drawn inputs: 7.2 arcsec, which holds every truncated
#: profile of `bright_sample_galaxies` (trunc 2" along the minor axis, q > 0.35) whole
INPUT_SIZE = 241


def hst_like_psf():
    """Obscured Airy of a 2.4 m aperture at 814 nm, slightly elliptical (the issue's HST-like PSF)."""
    return galsim.Airy(lam=814.0, diam=2.4, obscuration=0.33, scale_unit=galsim.arcsec).shear(g1=0.02, g2=-0.01)


def periodic_truth(profile, size: int, scale: float, rings: int = 2) -> np.ndarray:
    """Sample a GalSim profile (pixel included) on a periodic ``size`` x ``size`` grid, ``size`` odd.

    Parameters
    ----------
    profile : galsim.GSObject
        Must already include the pixel response.
    size : int
        Odd stamp side; the profile's origin lands on pixel size//2.
    scale : float
        Pixel scale, arcsec.
    rings : int
        Number of alias rings folded in.
    """
    assert size % 2 == 1
    n = (2 * rings + 1) * size
    dk = 2.0 * np.pi / (size * scale)
    kimage = galsim.ImageCD(galsim.BoundsI(-(n // 2), n // 2, -(n // 2), n // 2), scale=dk)
    profile.drawKImage(kimage)
    folded_index = (np.arange(n) - n // 2) % size
    spectrum = np.zeros((size, size), complex)
    np.add.at(spectrum, (folded_index[:, None], folded_index[None, :]), kimage.array)
    return np.fft.fftshift(np.fft.ifft2(spectrum).real)


#: periodic grid the inputs are rendered on before the central INPUT_SIZE pixels are cut out (28.8")
INPUT_RENDER_SIZE = 961


def sky_truth(profile, size: int, scale: float, period_factor: int = 5) -> np.ndarray:
    """A ``size`` x ``size`` stamp cut from the profile sampled on a much larger periodic grid.

    This is the stamp as cut from the sky (no wrap-around of the wings into it,
    up to the negligible wrap at ``period_factor`` times the stamp size).
    """
    big = period_factor * size
    start = big // 2 - size // 2
    return periodic_truth(profile, big, scale, rings=1)[start:start + size, start:start + size]


def observed(galaxy, psf, size: int = INPUT_SIZE, scale: float = PIXEL_SCALE):
    """The high-resolution stamp and its PSF stamp (pixel included), cut from exact GalSim renderings.

    ``drawImage`` renders an Airy-convolved profile with ~1e-4-of-peak errors
    (its FFT folding and k-range thresholds); here the profile is instead
    sampled from its exact transform (the Airy PSF is band-limited below the
    0.03" Nyquist frequency, so no aliasing arises) on a large periodic grid,
    and the central ``size`` pixels are kept: a truncated stamp, as real data are.
    """
    cut = slice(INPUT_RENDER_SIZE // 2 - size // 2, INPUT_RENDER_SIZE // 2 - size // 2 + size)
    pixel = galsim.Pixel(scale)
    image = periodic_truth(galsim.Convolve(galaxy, psf, pixel), INPUT_RENDER_SIZE, scale, rings=0)[cut, cut]
    psf_image = periodic_truth(galsim.Convolve(psf, pixel), INPUT_RENDER_SIZE, scale, rings=0)[cut, cut]
    return image, psf_image


#: hsm's default convergence threshold (1e-6) leaves ~1e-6 jitter in e; the comparisons need better
HSM_PARAMS = galsim.hsm.HSMParams(convergence_threshold=1e-10, max_mom2_iter=1000)


def adaptive_moments(image: np.ndarray):
    """(e1, e2, sigma) of galsim.hsm.FindAdaptiveMom (tightly converged) on a numpy image."""
    res = galsim.hsm.FindAdaptiveMom(galsim.Image(np.ascontiguousarray(image, dtype=np.float64), scale=1.0),
                                     hsmparams=HSM_PARAMS)
    return res.observed_e1, res.observed_e2, res.moments_sigma


def bright_sample_galaxies(count: int = 6, max_hlr: float = 0.6, trunc: float = 2.0, flux: float = 1000.0):
    """Realistic galaxies from the parametric fits of the bright (F814W < 22.5) COSMOS sample.

    Alternates single-Sérsic and bulge+disk fits, keeps half-light radii below
    ``max_hlr`` arcsec so the profiles fit the 5.8" input stamps, and truncates
    every component at ``trunc`` arcsec.
    """
    from shera_dask.catalog import parametric_fits

    fits = parametric_fits("cosmos23.5")
    out = []
    for want_bulge in (False, True) * count:
        for i in range(len(fits["ident"])):
            if len(out) >= count or int(fits["use_bulgefit"][i]) != int(want_bulge):
                continue
            if fits["ident"][i] in [g[0] for g in out]:
                continue
            if want_bulge:
                parts = []
                ok = True
                for comp, n in (("disk", 1.0), ("bulge", 4.0)):
                    hlr, q = fits[f"{comp}_hlr"][i], fits[f"{comp}_q"][i]
                    if not (0.05 < hlr < max_hlr and 0.35 < q <= 1.0):
                        ok = False
                        break
                    parts.append(galsim.Sersic(n=n, half_light_radius=hlr, trunc=trunc,
                                               flux=fits[f"{comp}_flux"][i])
                                 .shear(q=q, beta=fits[f"{comp}_beta"][i] * galsim.radians))
                if not ok:
                    continue
                gal = galsim.Add(parts)
            else:
                n, hlr, q = fits["sersic_n"][i], fits["sersic_hlr"][i], fits["sersic_q"][i]
                if not (0.5 <= n <= 5.0 and 0.05 < hlr < max_hlr and 0.35 < q <= 1.0):
                    continue
                gal = galsim.Sersic(n=n, half_light_radius=hlr, trunc=trunc).shear(
                    q=q, beta=fits["sersic_beta"][i] * galsim.radians)
            out.append((int(fits["ident"][i]), gal.withFlux(flux)))
            break
    return out


# --------------------------------------------------------------------------------------------
# Truth with a real (Tiny Tim) PSF stamp as the HST PSF.  A PSF stamp is not a GalSim
# profile, but its DTFT is exactly the PSF the kernel removes if the input is made *discretely*:
# the galaxy convolved with the 0.03" pixel (and a narrow Gaussian that bounds GalSim's FFT sizes) is
# sampled without further pixel response and convolved with the stamp; the truth is that
# pixel-convolved galaxy, rotated and sheared, convolved with the target PSF.

#: sigma (arcsec) of the Gaussian the galaxy is convolved with before sampling (bounds GalSim's k range)
SMOOTHING_SIGMA = 0.015


def pixel_convolved(galaxy, scale: float = PIXEL_SCALE):
    """The galaxy as the samples of `discretely_observed` represent it: with the pixel and the smoothing."""
    return galsim.Convolve(galaxy, galsim.Pixel(scale), galsim.Gaussian(sigma=SMOOTHING_SIGMA))


def discretely_observed(galaxy, psf_stamp: np.ndarray, size: int = INPUT_SIZE, scale: float = PIXEL_SCALE):
    """Samples of ``pixel_convolved(galaxy)`` on an odd ``size`` grid, fully convolved with ``psf_stamp``.

    Returns the input stamp, ``(size + my - 1, size + mx - 1)``, whose DTFT is the samples' DTFT times
    the stamp's (the full discrete convolution, nothing cut), centred as the kernel expects when the
    PSF's sides are odd.
    """
    from scipy.signal import fftconvolve

    assert psf_stamp.shape[0] % 2 == 1 and psf_stamp.shape[1] % 2 == 1
    samples = periodic_truth(pixel_convolved(galaxy, scale), size, scale, rings=1)
    return fftconvolve(samples, psf_stamp / psf_stamp.sum(), mode="full")


def stamp_target_truth(profile, stamp: np.ndarray, grid: int, size: int, scale: float) -> np.ndarray:
    """Truth for a target PSF given as a stamp on the target grid (its DTFT is the PSF, one alias).

    The profile's exact transform (no pixel: the stamp holds it) on the rfft frequencies of the
    odd ``grid``-periodic target grid, times the stamp's DTFT, inverted; the central ``size`` pixels.
    """
    assert grid % 2 == 1
    dk = 2.0 * np.pi / (grid * scale)
    kimage = galsim.ImageCD(galsim.BoundsI(-(grid // 2), grid // 2, -(grid // 2), grid // 2), scale=dk)
    profile.drawKImage(kimage)
    spectrum = np.fft.ifftshift(kimage.array)
    freq = 2.0 * np.pi * np.fft.fftfreq(grid) / scale
    ny, nx = stamp.shape
    ex = np.exp(-1j * np.outer(freq, (np.arange(nx) - nx // 2) * scale))
    ey = np.exp(-1j * np.outer(freq, (np.arange(ny) - ny // 2) * scale))
    gt = ey @ (stamp / stamp.sum()) @ ex.T
    full = np.fft.fftshift(np.fft.ifft2(spectrum * gt).real)
    start = grid // 2 - size // 2
    return full[start:start + size, start:start + size]


def tiny_tim_sample(count: int):
    """(ident, galaxy, Tiny Tim PSF stamp with odd sides) for `bright_sample_galaxies`, each its own PSF."""
    from shera_dask.catalog import open_catalog

    cat = open_catalog("cosmos23.5")
    out = []
    for ident, gal in bright_sample_galaxies(count):
        psf, _ = cat.psf(cat.index_of(ident))
        ny, nx = psf.shape
        # odd sides, keeping the centre pixel (ny // 2, nx // 2): drop the first row / column of even sides
        out.append((ident, gal, psf[1 - ny % 2:, 1 - nx % 2:]))
    return out
