"""Target (ground-based) PSFs, in Fourier space, with the target pixel response.

The kernel needs the target PSF's Fourier transform ``G_T(k)`` on the output
grid's frequencies and, for shape measurement, the PSF as it appears on the
target pixel grid.  Both are provided by :class:`TargetPSF` subclasses:

* :class:`StampPSF` -- a PSF image sampled on the target grid (for example an
  SDSS ``psField`` reconstruction).  It already contains the pixel response,
  so its Fourier transform is the discrete-time Fourier transform (DTFT) of
  the stamp, evaluated exactly at any frequency.
* :class:`GaussianPSF`, :class:`MoffatPSF`, :class:`KolmogorovPSF` -- analytic
  profiles evaluated in closed form in Fourier space and multiplied by the
  transform of the square target pixel.

Frequencies ``k`` are angular wavenumbers in radians per arcsec; every
transform is normalised to 1 at ``k = 0`` and uses the centre convention of
docs/interfaces.md "Conventions" (the origin of an N-pixel axis is index ``N // 2``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
from scipy import special

from .errors import InputError
from .fourier import dtft, output_frequencies, pixel_response, stamp_dtft
from .stamps import fwhm_from_moments, normalised_psf

#: FWHM of a Gaussian in units of its sigma
GAUSSIAN_FWHM_PER_SIGMA = 2.0 * math.sqrt(2.0 * math.log(2.0))
#: FWHM of the long-exposure Kolmogorov PSF in units of lambda / r0
KOLMOGOROV_FWHM_PER_LAMBDA_OVER_R0 = 0.97586342986  # half maximum of the Hankel transform of the OTF below
#: the phase structure function D(r) = 2 C (r / r0)^(5/3) of Kolmogorov turbulence: C = ((24/5) Gamma(6/5))^(5/6)
KOLMOGOROV_OTF_CONSTANT = (24.0 / 5.0 * math.gamma(6.0 / 5.0)) ** (5.0 / 6.0)
#: aliases of an analytic PSF whose transform stays below this everywhere on the grid are dropped
ALIAS_NEGLIGIBLE = 1e-12
#: at most this many rings of aliases are folded in (a PSF needing more is grossly undersampled)
MAX_ALIAS_ORDER = 4
#: transforms kept per PSF, one per grid size (the kernel's internal grid varies between galaxies)
CACHE_SIZES = 16


def _remember(cache: dict, key, value):
    """Store ``value`` in a small first-in-first-out cache and return it."""
    if len(cache) >= CACHE_SIZES:
        cache.pop(next(iter(cache)))
    cache[key] = value
    return value


class TargetPSF:
    """Base class of target PSFs: a profile at a target pixel scale.

    Subclasses implement :meth:`fourier`; :meth:`fourier_grid` and
    :meth:`image` follow from it.
    """

    scale: float

    @property
    def fwhm(self) -> float:
        """Full width at half maximum in arcsec (of the profile including the pixel)."""
        raise NotImplementedError

    def fourier(self, kx, ky) -> np.ndarray:
        """Fourier transform at wavenumbers ``(kx, ky)`` in rad/arcsec (broadcast), 1 at k = 0."""
        raise NotImplementedError

    def fourier_grid(self, size: int) -> np.ndarray:
        """Transform on the ``(size, size // 2 + 1)`` real-FFT grid of a target stamp."""
        kx, ky = output_frequencies(size, self.scale)
        return self.fourier(kx, ky)

    def aliased_fourier_grid(self, size: int) -> tuple[np.ndarray, np.ndarray]:
        """Transform on the real-FFT grid and on its aliases ``k + 2 pi m / scale``.

        A continuous profile sampled at the target pixels folds the power it
        has beyond the Nyquist frequency back into the grid; the kernel
        evaluates the galaxy at every alias where the PSF is not negligible.
        A stamp's transform is already periodic, so it has the single alias m = 0.

        Returns
        -------
        gt : ndarray (A, size, size // 2 + 1), complex
        offsets : ndarray (A, 2)
            The (kx, ky) shift of each alias in rad/arcsec; alias 0 is (0, 0).
        """
        return self.fourier_grid(size)[np.newaxis], np.zeros((1, 2))

    def image(self, size: int) -> np.ndarray:
        """The PSF as sampled on a ``size`` x ``size`` target stamp, centred on pixel size//2, sum 1."""
        gt, _ = self.aliased_fourier_grid(size)
        img = np.fft.fftshift(np.fft.irfft2(gt.sum(axis=0), s=(size, size)))
        return img / img.sum()

    def describe(self) -> dict:
        """JSON-friendly description (for FITS headers and store attributes)."""
        raise NotImplementedError

    def holds_grid(self, size: int) -> bool:
        """Whether the transform on the ``size`` grid is in this PSF's own cache (False without a cache)."""
        cache = getattr(self, "_cache", None)
        return isinstance(cache, dict) and size in cache

    def release_grid(self, size: int) -> None:
        """Drop the transform on the ``size`` grid from this PSF's own cache, if it is there.

        For a one-off large grid (the kernel's wrap-around reference), so that the cache's few
        entries are kept for the grids that come back.
        """
        cache = getattr(self, "_cache", None)
        if isinstance(cache, dict):
            cache.pop(size, None)

    def __getstate__(self):
        # a PSF travels to a worker (inside its run's configuration) without its cached Fourier
        # grids: each process fills its own, as it does for a PSF built there
        state = dict(self.__dict__)
        if isinstance(state.get("_cache"), dict):
            state["_cache"] = {}
        return state


@dataclass(eq=False)
class StampPSF(TargetPSF):
    """A target PSF given as an image of the effective PSF (already pixel-convolved), in pixel coordinates.

    Parameters
    ----------
    array : ndarray (ny, nx)
        PSF samples; need not be square or normalised.  Its centre is pixel
        ``(ny // 2, nx // 2)``.
    scale : float
        The target pixel scale (arcsec/pixel): the side of the square target
        pixel in the kernel's frame.
    bias : float
        Soft bias to subtract first (e.g. 1000 for SDSS ``psField`` stamps).
    name : str
        Where the stamp came from (recorded in outputs).
    sampling : float
        Spacing of the samples in target pixels (PSFEx's ``PSF_SAMP``): 1 for a
        stamp on the target grid, 0.5 for a model super-sampled twice.  With
        ``sampling != 1`` the samples are taken as those of the band-limited
        effective PSF whose transform is their DTFT (sample spacing
        ``h = sampling * scale``) on one period ``|kx|, |ky| <= pi / h`` (half
        weight on the band's edges, a quarter on its corners, so that the PSF
        is real) and zero outside it; the image on the target grid is then
        the sum of that transform's aliases ``k + 2 pi m / scale``.  For
        ``sampling = 1 / K`` (K an integer) that image is exactly every K-th
        sample through the centre.
    """

    array: np.ndarray
    scale: float
    bias: float = 0.0
    name: str = "stamp"
    sampling: float = 1.0
    _cache: dict = field(default_factory=dict, repr=False)

    def __post_init__(self):
        raw = np.asarray(self.array)
        if not np.issubdtype(raw.dtype, np.number):
            raise InputError(f"target PSF {self.name!r}: pixel values are not numbers")
        # cast before subtracting: an unsigned integer stamp would wrap around below the bias
        arr = raw.astype(np.float64) - float(self.bias)
        if not (self.scale > 0):
            raise InputError(f"target PSF {self.name!r}: pixel scale must be > 0, got {self.scale}")
        self.sampling = float(self.sampling)
        if not (self.sampling > 0 and math.isfinite(self.sampling)):
            raise InputError(f"target PSF {self.name!r}: the sample spacing must be a positive number of target "
                             f"pixels, got {self.sampling}")
        self.array, self.original_sum = normalised_psf(arr, f"target PSF {self.name!r}")

    @property
    def super_sampled(self) -> bool:
        """Whether the samples are not on the target grid (``sampling != 1``)."""
        return self.sampling != 1.0

    def fourier(self, kx, ky) -> np.ndarray:
        kx, ky = np.broadcast_arrays(np.asarray(kx, float), np.asarray(ky, float))
        h = self.sampling * self.scale
        out = dtft(self.array, kx * h, ky * h)
        if self.super_sampled:
            out = out * band_weight(kx * h) * band_weight(ky * h)
        return out

    def fourier_grid(self, size: int) -> np.ndarray:
        if self.super_sampled:
            return self.aliased_fourier_grid(size)[0][0]
        if size not in self._cache:
            kx, ky = output_frequencies(size, self.scale)
            _remember(self._cache, size, stamp_dtft(self.array, kx, ky, self.scale))
        return self._cache[size]

    def aliased_fourier_grid(self, size: int) -> tuple[np.ndarray, np.ndarray]:
        if not self.super_sampled:
            return super().aliased_fourier_grid(size)
        if size not in self._cache:
            _remember(self._cache, size, self._band_limited_aliases(size))
        return self._cache[size]

    def _band_limited_aliases(self, size: int):
        """The aliases ``k + 2 pi m / scale`` that meet the band ``|k h| <= pi``, with the transform there.

        Frequencies are handled as integers ``j + m size`` (units of ``2 pi / (size scale)``), so that
        the band's edge ``|j + m size| = size / (2 sampling)`` is found exactly.
        """
        jx = np.arange(size // 2 + 1)
        jy = np.concatenate([np.arange((size + 1) // 2), np.arange(-(size // 2), 0)])  # fftfreq order, integers
        edge = size / (2.0 * self.sampling)
        reach = int(math.floor(0.5 + 1.0 / (2.0 * self.sampling))) + 1
        h = self.sampling * self.scale
        unit = 2.0 * np.pi / (size * self.scale)
        spectrum = self._alias_spectrum(size)
        grids, offsets = [], []
        for my in range(-reach, reach + 1):
            wy = _integer_band_weight(jy + my * size, edge)
            if not wy.any():
                continue
            for mx in range(-reach, reach + 1):
                wx = _integer_band_weight(jx + mx * size, edge)
                if not wx.any():
                    continue
                if spectrum is not None:  # every alias is a bin of one larger DFT
                    n = spectrum.shape[0]
                    values = spectrum[np.ix_((jy + my * size) % n, (jx + mx * size) % n)]
                else:
                    kx = ((jx + mx * size) * unit)[np.newaxis, :]
                    ky = ((jy + my * size) * unit)[:, np.newaxis]
                    values = stamp_dtft(self.array, kx, ky, h)
                grids.append(values * wy[:, None] * wx[None, :])
                offsets.append((mx * 2.0 * np.pi / self.scale, my * 2.0 * np.pi / self.scale))
        # alias 0 first, as the kernel's callers expect
        order = sorted(range(len(offsets)), key=lambda i: (offsets[i] != (0.0, 0.0),))
        return np.array([grids[i] for i in order]), np.array([offsets[i] for i in order], float)

    def _alias_spectrum(self, size: int):
        """The samples' DTFT at every frequency ``2 pi J / (K size)`` (J integer), as one FFT, or None.

        For ``sampling = 1 / K`` (K an integer) the frequencies of the target grid and of all its aliases
        are, in radians per sample, ``2 pi (j + m size) / (K size)``: the bins of the DFT of the samples
        zero-padded to ``K size`` (exact, since the stamp then fits the padded period).  None where
        1 / sampling is not an integer or the stamp is larger than that period (then each alias is a
        direct DTFT).
        """
        k = round(1.0 / self.sampling)
        n = k * size
        if abs(k * self.sampling - 1.0) > 1e-12 or max(self.array.shape) > n:
            return None
        ny, nx = self.array.shape
        padded = np.zeros((n, n))
        y0, x0 = n // 2 - ny // 2, n // 2 - nx // 2
        padded[y0:y0 + ny, x0:x0 + nx] = self.array
        return np.fft.fft2(np.fft.ifftshift(padded))

    def image(self, size: int) -> np.ndarray:
        ny, nx = self.array.shape
        if ny == nx == size and not self.super_sampled:
            return self.array.copy()
        return super().image(size)

    @cached_property
    def fwhm(self) -> float:
        return fwhm_from_moments(self.array) * self.scale * self.sampling

    def describe(self) -> dict:
        out = {"kind": "stamp", "name": self.name, "scale": self.scale, "bias": self.bias,
               "shape": list(self.array.shape), "original_sum": float(self.original_sum)}
        if self.super_sampled:
            out["sampling"] = self.sampling
        return out


#: frequencies within this fraction of the band edge of a super-sampled stamp are on the edge
BAND_EDGE_RTOL = 1e-9


def band_weight(q) -> np.ndarray:
    """Weight of the band ``|q| <= pi`` (q in radians per sample): 1 inside, 1/2 on the edge, 0 outside."""
    a = np.abs(np.asarray(q, float))
    edge = np.abs(a - np.pi) <= BAND_EDGE_RTOL * np.pi
    return np.where(edge, 0.5, (a < np.pi).astype(float))


def _integer_band_weight(index, edge: float) -> np.ndarray:
    """:func:`band_weight` of integer frequencies ``index`` for a band edge at ``edge`` (same units)."""
    a = np.abs(np.asarray(index, float))
    on_edge = np.abs(a - edge) <= BAND_EDGE_RTOL * max(edge, 1.0)
    return np.where(on_edge, 0.5, (a < edge).astype(float))


def shear_matrix(g1: float, g2: float) -> np.ndarray:
    """The area-preserving shear ``S`` (2, 2) that maps a round profile's coordinates to sheared ones.

    ``S = (1 - |g|^2)^(-1/2) [[1 + g1, g2], [g2, 1 - g1]]`` is the inverse of the
    lensing Jacobian (paper eq. E:jacobian): positive ``g1`` stretches along x,
    positive ``g2`` along the x = y diagonal, and ``det S = 1``.  A profile
    ``p(x)`` sheared by ``g`` is ``p(S^-1 x)``; its transform is ``P(S k)``
    (``S`` is symmetric).
    """
    norm = 1.0 / math.sqrt(1.0 - g1 * g1 - g2 * g2)
    return norm * np.array([[1.0 + g1, g2], [g2, 1.0 - g1]])


@dataclass(eq=False)
class AnalyticPSF(TargetPSF):
    """Common part of the analytic profiles.

    A round profile of FWHM ``profile_fwhm`` (arcsec, before the pixel), sheared
    by the reduced shear ``(g1, g2)`` (area-preserving, so ``fwhm`` stays the
    geometric mean of the major- and minor-axis FWHMs), seen through square
    pixels of ``scale`` arcsec.

    ``frame`` (2, 2), optional: the profile is on the sky and the pixels are those of a
    local WCS whose Jacobian (sky arcsec per pixel) is ``scale * frame`` (see
    :func:`shera_dask.wcs.pixel_frame`): the kernel's frame is then the pixel grid with
    pixel side ``scale``, and the profile's transform is read at ``frame^(-T) k``.
    """

    profile_fwhm: float
    scale: float
    g1: float = 0.0
    g2: float = 0.0
    frame: np.ndarray | None = None

    def __post_init__(self):
        name = type(self).__name__
        if not (self.profile_fwhm > 0 and np.isfinite(self.profile_fwhm)):
            raise InputError(f"{name}: fwhm must be a positive number, got {self.profile_fwhm}")
        if not (self.scale > 0 and np.isfinite(self.scale)):
            raise InputError(f"{name}: pixel scale must be positive, got {self.scale}")
        self.g1, self.g2 = float(self.g1), float(self.g2)
        if not (np.isfinite(self.g1) and np.isfinite(self.g2) and self.g1 ** 2 + self.g2 ** 2 < 1.0):
            raise InputError(f"{name}: the PSF shear needs |g| < 1, got g1={self.g1}, g2={self.g2}")
        if self.frame is not None:
            frame = np.array(self.frame, dtype=float).reshape(2, 2)
            if not (np.all(np.isfinite(frame)) and abs(np.linalg.det(frame)) > 0):
                raise InputError(f"{name}: the pixel frame must be a finite, invertible 2 x 2 matrix, got "
                                 f"{frame.tolist()}")
            frame.flags.writeable = False
            self.frame = frame
        self._cache = {}

    @property
    def sheared(self) -> bool:
        """Whether the profile is sheared (anisotropic)."""
        return self.g1 != 0.0 or self.g2 != 0.0

    def profile_fourier(self, k) -> np.ndarray:
        """Transform of the round profile alone (no shear, no pixel) at |k| in rad/arcsec."""
        raise NotImplementedError

    def fourier(self, kx, ky) -> np.ndarray:
        kx = np.asarray(kx, float)
        ky = np.asarray(ky, float)
        if self.frame is not None:
            # the sky profile P(S q) at q = frame^(-T) k (k: the pixel frame's frequency)
            shear = shear_matrix(self.g1, self.g2) if self.sheared else np.eye(2)
            (a, b), (c, d) = shear @ np.linalg.inv(self.frame).T
            k = np.hypot(a * kx + b * ky, c * kx + d * ky)
        elif self.sheared:
            (a, b), (_, d) = shear_matrix(self.g1, self.g2)
            k = np.hypot(a * kx + b * ky, b * kx + d * ky)
        else:
            k = np.hypot(kx, ky)
        return (self.profile_fourier(k) * pixel_response(kx, ky, self.scale)).astype(complex)

    def fourier_grid(self, size: int) -> np.ndarray:
        return self.aliased_fourier_grid(size)[0][0]

    def aliased_fourier_grid(self, size: int) -> tuple[np.ndarray, np.ndarray]:
        if size not in self._cache:
            kx, ky = output_frequencies(size, self.scale)
            period = 2.0 * np.pi / self.scale
            grids, offsets = [], []
            for order in range(MAX_ALIAS_ORDER + 1):
                ring = [(mx, my) for mx in range(-order, order + 1) for my in range(-order, order + 1)
                        if max(abs(mx), abs(my)) == order]
                ring_grids = [self.fourier(kx + mx * period, ky + my * period) for mx, my in ring]
                if order > 0 and max(np.abs(g).max() for g in ring_grids) < ALIAS_NEGLIGIBLE:
                    break
                grids += ring_grids
                offsets += [(mx * period, my * period) for mx, my in ring]
            _remember(self._cache, size, (np.array(grids), np.array(offsets, float)))
        return self._cache[size]

    @property
    def fwhm(self) -> float:
        return self.profile_fwhm

    def describe(self) -> dict:
        out = {"kind": self.kind, "fwhm": self.profile_fwhm, "scale": self.scale}
        if self.sheared:
            out.update(g1=self.g1, g2=self.g2)
        if self.frame is not None:
            out["frame"] = self.frame.tolist()
        return out


class GaussianPSF(AnalyticPSF):
    """Gaussian of the given FWHM (arcsec), sheared by ``(g1, g2)``, observed with square pixels of ``scale`` arcsec."""

    kind = "gaussian"

    def __init__(self, fwhm: float, scale: float, g1: float = 0.0, g2: float = 0.0, frame=None):
        super().__init__(fwhm, scale, g1, g2, frame)

    @property
    def sigma(self) -> float:
        return self.profile_fwhm / GAUSSIAN_FWHM_PER_SIGMA

    def profile_fourier(self, k):
        return np.exp(-0.5 * (k * self.sigma) ** 2)


class KolmogorovPSF(AnalyticPSF):
    """Long-exposure Kolmogorov seeing PSF of the given FWHM (arcsec), sheared by ``(g1, g2)``, with square pixels.

    Its optical transfer function is ``exp(-C (lambda f / r0)^(5/3))`` for
    spatial frequency ``f = k / 2 pi``, with C = ((24/5) Gamma(6/5))^(5/6) = 3.44198
    (often rounded to 3.44) and FWHM = 0.9758634 lambda / r0.
    """

    kind = "kolmogorov"

    def __init__(self, fwhm: float, scale: float, g1: float = 0.0, g2: float = 0.0, frame=None):
        super().__init__(fwhm, scale, g1, g2, frame)

    def profile_fourier(self, k):
        lam_over_r0 = self.profile_fwhm / KOLMOGOROV_FWHM_PER_LAMBDA_OVER_R0
        return np.exp(-KOLMOGOROV_OTF_CONSTANT * (k * lam_over_r0 / (2.0 * np.pi)) ** (5.0 / 3.0))


class MoffatPSF(AnalyticPSF):
    """Untruncated Moffat profile ``(1 + (r/r_d)^2)^(-beta)`` (beta > 1), sheared by ``(g1, g2)``, with square pixels.

    Its transform is ``2^(2-beta) / Gamma(beta-1) (k r_d)^(beta-1) K_(beta-1)(k r_d)``.
    Moffat wings decay slowly in Fourier space only for small beta; the
    kernel's band-limit check reports where that matters.
    """

    kind = "moffat"

    def __init__(self, fwhm: float, scale: float, beta: float = 3.5, g1: float = 0.0, g2: float = 0.0,
                 frame=None):
        if not beta > 1:
            raise InputError(f"MoffatPSF: beta must be > 1 for a finite flux, got {beta}")
        self.beta = float(beta)
        super().__init__(fwhm, scale, g1, g2, frame)

    @property
    def scale_radius(self) -> float:
        return self.profile_fwhm / (2.0 * math.sqrt(2.0 ** (1.0 / self.beta) - 1.0))

    def profile_fourier(self, k):
        nu = self.beta - 1.0
        z = np.asarray(k) * self.scale_radius
        out = np.ones_like(z, dtype=float)
        pos = z > 0
        zp = z[pos]
        # log form avoids overflow of z^nu and underflow of K_nu at large z
        with np.errstate(under="ignore"):
            out[pos] = np.exp((2.0 - self.beta) * math.log(2.0) - special.gammaln(nu)
                              + nu * np.log(zp) + np.log(special.kve(nu, zp)) - zp)
        return out

    def describe(self) -> dict:
        return {**super().describe(), "beta": self.beta}


ANALYTIC_PSFS = {"gaussian": GaussianPSF, "kolmogorov": KolmogorovPSF, "moffat": MoffatPSF}






def analytic_psf_from_string(spec: str, scale: float) -> TargetPSF | None:
    """Parse the command-line form ``KIND:FWHM[:BETA][:KEY=VALUE...]`` of an analytic PSF.

    ``KIND`` is gaussian, kolmogorov or moffat; ``FWHM`` in arcsec; a bare third
    number is the Moffat ``beta``; ``KEY=VALUE`` items set ``beta``, ``g1`` or
    ``g2`` (e.g. ``moffat:0.7:beta=3:g1=0.03:g2=-0.02``).

    Returns
    -------
    TargetPSF or None
        None when ``KIND`` is not an analytic profile (the caller reads a stamp).

    Raises
    ------
    InputError
        For a missing FWHM, a value that is not a number, or an unknown key.
    """
    head, _, rest = spec.partition(":")
    kind = head.lower()
    if kind not in ANALYTIC_PSFS:
        return None
    allowed = ("beta", "g1", "g2") if kind == "moffat" else ("g1", "g2")
    form = f"{kind}:FWHM" + ("[:BETA]" if kind == "moffat" else "") + "[:g1=G1][:g2=G2]"
    positional, named = [], {}
    for item in rest.split(":") if rest else []:
        key, eq, value = item.partition("=")
        if eq:
            key = key.strip().lower()
            if key not in allowed or key in named:
                raise InputError(f"--target-psf {spec!r}: unknown or repeated key {key!r}; expected {form}")
        elif named or len(positional) >= (2 if kind == "moffat" else 1):
            raise InputError(f"--target-psf {spec!r}: unexpected item {item!r}; expected {form}")
        try:
            number = float(value if eq else item)
        except ValueError:
            raise InputError(f"--target-psf {spec!r}: {item!r} is not a number; expected {form}") from None
        if eq:
            named[key] = number
        else:
            positional.append(number)
    if not positional:
        raise InputError(f"--target-psf {spec!r}: give the FWHM in arcsec, e.g. {kind}:0.8")
    if len(positional) == 2:
        if "beta" in named:
            raise InputError(f"--target-psf {spec!r}: beta given twice")
        named["beta"] = positional[1]
    return ANALYTIC_PSFS[kind](positional[0], scale, **named)
