"""Noise: survey noise models, seeded realisations, and the COSMOS correlated noise.

Four things live here (DESIGN.md section 4 "Noise", paper sections 6.4, 8.5, 10):

* the run configuration's ``noise:`` section (:class:`NoiseConfig`) and the
  matching ``shera-dask simulate`` flags (:func:`add_noise_arguments`,
  :func:`noise_config_from_args`);
* seeded noise realisations (:func:`noise_realizations`; the streams: :mod:`shera_dask.streams`):
  every random stream comes from ``SeedSequence((seed, galaxy_id, variant,
  realization))``, so the numbers do not depend on batching or worker count;
* correlated noise on the input (COSMOS) grid: the bundled correlation function
  (:func:`cosmos_correlation`), correlated Gaussian fields with a given
  correlation function (:func:`correlated_noise`), an estimate of the
  correlation function from a stamp's empty pixels
  (:func:`correlation_from_pixels`) and noise padding (:func:`pad_with_noise`);
* propagation of that noise through the (linear) reconvolution kernel
  (:func:`propagated_noise_power`, :func:`output_correlation`,
  :func:`noise_summary`), whitening (:func:`whitening_shortfall`,
  :func:`whitening_noise`) and N-fold symmetrization, the cheaper alternative
  (:func:`symmetrized_power`, :func:`symmetrization_shortfall`,
  :func:`symmetrizing_noise`).

Normalisation used throughout
-----------------------------
For an output image ``o`` of ``M x M`` pixels, ``F = rfft2(ifftshift(o))``
(shape ``(M, M//2+1)``).  "Power" always means the expectation ``E|F(k)|^2``
in counts^2, *not* divided by ``M^2``.  White noise of variance ``s2`` per pixel
has power ``M^2 s2`` at every k.  So ``power / M^2`` is a spectral density in
variance units and whitening to ``s2`` is possible iff ``max_k power/M^2 <= s2``.

Recipe for the workflow (one galaxy ``g``, catalogue IDENT ``ident``)
--------------------------------------------------------------------
::

    xi = cosmos_correlation(g.noise_variance)            # or correlation_from_pixels(g.image)
    if cfg.padding == "noise":                            # before the kernel
        stamp = pad_with_noise(g.image, n_c, xi, None, rng_for(seed, ident, PADDING_STREAM, 0))
    T, qx, qy, _ = kernel.transfer_function(psf, target, jac, pixel_scale=..., size=M)
    power = propagated_noise_power(xi, T, qx, qy, flux_scale=flux / input_flux)   # n_input=None
    summary = noise_summary(power)                        # per (shear, rotation): store it
    shortfall = whitening_shortfall(power, cfg.pixel_variance)   # > 0: flag (on_shortfall "flag")
    # symmetrize instead of whiten: symmetrization_shortfall(power, cfg.symmetrize, cfg.pixel_variance)
    noisy = noise_realizations(images, cfg, seed=seed, galaxy_id=ident,
                               propagated_power=power if (cfg.whiten or cfg.symmetrize) else None)

``T`` is computed at the output stamp size M (not the kernel's internal grid):
the stationary power ``M^2 P_out`` on the stamp's own frequencies is what
whitening tops up.  It describes the noise correctly where the (padded) noisy
input covers the preimage of the output stamp plus the kernel's reach; with
zero padding of a smaller stamp the output noise is not stationary and cannot
be whitened.

Correlation functions are 2-D arrays ``xi[dy + c, dx + c]`` (odd size, centre
``c = shape//2``) in counts^2, ``xi(0) =`` the pixel variance, on the grid of the
image they describe.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import _UNSET, ConfigError, InputError
from .streams import NOISE_STAMP_STREAM, rng_for, variant_index

__all__ = [
    "NOISE_KINDS",
    "NoiseConfig",
    "add_noise_arguments",
    "noise_config_from_args",
    "noise_realizations",
    "COSMOS_CF_PATH",
    "cosmos_correlation",
    "correlated_noise",
    "correlation_from_pixels",
    "pad_with_noise",
    "correlation_power",
    "cross_power",
    "propagated_noise_power",
    "cropped_noise_power",
    "rfft_weights",
    "output_correlation",
    "noise_summary",
    "whitening_shortfall",
    "whitening_noise",
    "symmetrized_power",
    "symmetrization_shortfall",
    "symmetrizing_noise",
    "noise_field_through_transfer",
    "cosmos_noise_shear_test",
    "cosmos_noise_shear_validation",
]

NOISE_KINDS = ("none", "white", "sky", "poisson")
_SHORTFALL = ("raise", "flag")
_PADDING = ("zero", "noise")
_CORRELATION = ("cosmos", "estimate")

#: the measured COSMOS F814W noise correlation function (81 x 81, 0.03"/pixel,
#: relative units: scale it so that its centre is the galaxy's NOISE_VARIANCE)
COSMOS_CF_PATH = Path(__file__).parent / "data" / "cosmos" / "acs_I_unrot_sci_20_cf.fits"


# --------------------------------------------------------------------------- configuration


@dataclass(frozen=True)
class NoiseConfig:
    """The ``noise:`` section of a run configuration.

    Attributes
    ----------
    kind : {"none", "white", "sky", "poisson"}
        ``"white"``: Gaussian noise of ``variance`` per pixel (output counts^2).
        ``"sky"``: Gaussian noise of variance ``sky/gain + dark_variance``
        (paper ``E:skyvar``; ``sky`` in output counts per pixel, ``gain`` in
        electrons per count, ``dark_variance`` in counts^2).
        ``"poisson"``: Poisson noise of sky + object in electrons
        (``gain * (image + sky)``), converted back to counts, sky subtracted,
        plus Gaussian dark/read noise of ``dark_variance``.
    variance : float
        Per-pixel variance for ``kind="white"`` (counts^2).
    sky, gain, dark_variance : float
        Sky level (counts/pixel), gain (e-/count), dark + read variance (counts^2).
    realizations : int
        Independent noise realisations per noiseless image.
    whiten : bool
        Top the propagated COSMOS noise up to white noise of the requested
        background variance instead of adding white noise on top of it.
    symmetrize : int
        0 (off) or N, even, >= 4: add only the noise that makes the propagated
        COSMOS noise power N-fold symmetric (:func:`symmetrized_power`), plus
        white noise up to the requested background variance; cheaper than
        whitening (less added noise), not white.  Excludes ``whiten``.
    on_shortfall : {"raise", "flag"}
        What whitening does where the requested variance is below the propagated
        noise at some wavenumber (symmetrization: where it is below the variance
        of the symmetrized noise): raise :class:`~shera_dask.errors.InputError`,
        or add what it can and let the caller flag the galaxy.
    padding : {"zero", "noise"}
        How input stamps are padded to the kernel's input size.
    correlation : {"cosmos", "estimate"}
        Source of the input noise correlation function: the bundled COSMOS
        function scaled to the galaxy's NOISE_VARIANCE, or estimated from the
        stamp's empty pixels.
    propagate : bool
        Propagate the input's own noise through the kernel and store its
        summary per galaxy and variant (``propagated_noise_variance``,
        ``propagated_noise_power_max`` in the store) even without whitening,
        which always propagates it.  Costs one extra NUFFT of the PSF per galaxy.
    paired : bool
        Give every shear set of a (galaxy, rotation, realisation) the same
        noise field (the stream of shear set 0, ``rng_for(seed, galaxy,
        variant_index(0, rotation), realisation)``), instead of an independent
        field per shear set.  The noise is then common to the shear sets and
        largely cancels in the fitted slope ``m``, whose expectation is
        unchanged: the noise bias of a few galaxies is measured far more
        precisely.  White and sky noise are then identical across shear sets;
        Poisson noise and whitening/symmetrizing fields, which depend on each
        image, come from the same random numbers.
    """

    kind: str = "none"
    variance: float = 0.0
    sky: float = 0.0
    gain: float = 1.0
    dark_variance: float = 0.0
    realizations: int = 1
    whiten: bool = False
    symmetrize: int = 0
    on_shortfall: str = "raise"
    padding: str = "zero"
    correlation: str = "cosmos"
    propagate: bool = False
    paired: bool = False

    def __post_init__(self):
        self.validate()

    # the value checks live in one place so that from_dict and direct
    # construction give the same messages
    def validate(self) -> None:
        """Raise :class:`ConfigError` naming the first bad key."""
        def bad(key, why):
            raise _noise_error(key, f"{why} (got {getattr(self, key)!r})", getattr(self, key))

        if self.kind not in NOISE_KINDS:
            bad("kind", f"must be one of {', '.join(NOISE_KINDS)}")
        for key in ("variance", "sky", "gain", "dark_variance"):
            v = getattr(self, key)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
                bad(key, "must be a number")
            if not math.isfinite(v) or v < 0:
                bad(key, "must be finite and >= 0")
        if self.gain <= 0:
            bad("gain", "must be > 0 (electrons per count)")
        if isinstance(self.realizations, bool) or not isinstance(self.realizations, (int, np.integer)):
            bad("realizations", "must be an integer")
        if self.realizations < (0 if self.kind == "none" else 1):
            bad("realizations", "must be >= 1 when noise is added")
        for key in ("whiten", "propagate", "paired"):
            if not isinstance(getattr(self, key), (bool, np.bool_)):
                bad(key, "must be true or false")
        if self.on_shortfall not in _SHORTFALL:
            bad("on_shortfall", f"must be one of {', '.join(_SHORTFALL)}")
        if self.padding not in _PADDING:
            bad("padding", f"must be one of {', '.join(_PADDING)}")
        if self.correlation not in _CORRELATION:
            bad("correlation", f"must be one of {', '.join(_CORRELATION)}")
        if self.kind == "white" and self.variance <= 0:
            bad("variance", "must be > 0 for kind 'white'")
        if self.kind == "sky" and self.sky / self.gain + self.dark_variance <= 0:
            bad("sky", "sky/gain + dark_variance must be > 0 for kind 'sky'")
        if self.whiten and self.kind == "none":
            bad("whiten", "needs a noise kind other than 'none' (the level to whiten to)")
        n = self.symmetrize
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or (n != 0 and (n < 4 or n % 2)):
            bad("symmetrize", "must be 0 (off) or an even integer >= 4 (N-fold symmetry)")
        if n and self.whiten:
            bad("symmetrize", "cannot be combined with whiten (whitening already makes the noise symmetric)")
        if n and self.kind == "none":
            bad("symmetrize", "needs a noise kind other than 'none' (the background variance to reach)")

    @property
    def pixel_variance(self) -> float:
        """Background (object-free) variance per output pixel, counts^2."""
        if self.kind == "white":
            return float(self.variance)
        if self.kind in ("sky", "poisson"):
            return float(self.sky / self.gain + self.dark_variance)
        return 0.0

    @classmethod
    def from_dict(cls, data: dict | None) -> "NoiseConfig":
        """Build from the ``noise:`` mapping of a configuration (``None`` -> no noise)."""
        if data is None:
            return cls()
        if not isinstance(data, dict):
            raise ConfigError(f"must be a mapping, got {type(data).__name__}", value=data,
                              text=f"noise: must be a mapping, got {type(data).__name__}")
        fields = {f.name: f for f in dataclasses.fields(cls)}
        for key in data:
            if key not in fields:
                raise _noise_error(key, f"unknown key (known: {', '.join(fields)})")
        values = dict(data)
        if values.get("symmetrize", 0) is None or values.get("symmetrize") is False:
            values["symmetrize"] = 0
        for key in ("variance", "sky", "gain", "dark_variance"):
            if key in values and isinstance(values[key], str):
                try:
                    values[key] = float(values[key])
                except ValueError:
                    raise _noise_error(key, f"must be a number (got {values[key]!r})", values[key]) from None
        for key in ("variance", "sky", "gain", "dark_variance"):
            if key in values and isinstance(values[key], (int, np.integer)) and not isinstance(values[key], bool):
                values[key] = float(values[key])
        return cls(**values)

    def to_dict(self) -> dict:
        """Plain dict (JSON/YAML-able), the inverse of :meth:`from_dict`."""
        return dataclasses.asdict(self)


def _noise_error(key: str, message: str, value=_UNSET) -> ConfigError:
    """The error of noise key ``key``: keyed locally (a run configuration puts it under ``noise``),
    worded ``noise.KEY: ...`` where the section is checked on its own (``shera-dask simulate`` flags)."""
    return ConfigError(message, key=key, value=value, text=f"noise.{key}: {message}")


def add_noise_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the noise flags of ``shera-dask simulate`` to ``parser``.

    Flags: ``--noise {none,white,sky,poisson}``, ``--noise-variance V``
    (counts^2, kind white), ``--sky S`` (counts/pixel), ``--gain G``
    (e-/count), ``--dark-variance D`` (counts^2), ``--realizations N``,
    ``--whiten`` (top the propagated COSMOS noise up to white noise),
    ``--symmetrize N`` (make it N-fold symmetric instead), ``--on-shortfall {raise,flag}``, ``--padding {zero,noise}``,
    ``--noise-correlation {cosmos,estimate}`` and ``--seed`` (run seed; added
    only if the parser has no ``--seed`` yet).
    """
    d = NoiseConfig()
    g = parser.add_argument_group("noise")
    g.add_argument("--noise", choices=NOISE_KINDS, default=d.kind,
                   help="noise model added to the simulated images (default: %(default)s)")
    g.add_argument("--noise-variance", type=float, default=None, metavar="V",
                   help="per-pixel variance in output counts^2 for --noise white")
    g.add_argument("--sky", type=float, default=d.sky, metavar="S",
                   help="sky level, counts/pixel (--noise sky|poisson)")
    g.add_argument("--gain", type=float, default=d.gain, metavar="G",
                   help="gain, electrons per count (default: %(default)s)")
    g.add_argument("--dark-variance", type=float, default=d.dark_variance, metavar="D",
                   help="dark + read-noise variance, counts^2")
    g.add_argument("--realizations", type=int, default=d.realizations, metavar="N",
                   help="independent noise realisations per image (default: %(default)s)")
    g.add_argument("--whiten", action="store_true",
                   help="whiten the propagated COSMOS noise to the requested level")
    g.add_argument("--symmetrize", type=int, default=d.symmetrize, metavar="N",
                   help="make the propagated COSMOS noise N-fold symmetric (N even >= 4; 0: off)")
    g.add_argument("--on-shortfall", choices=_SHORTFALL, default=d.on_shortfall,
                   help="when whitening or symmetrizing is impossible: raise or flag the galaxy")
    g.add_argument("--padding", choices=_PADDING, default=d.padding,
                   help="pad input stamps with zeros or with correlated noise")
    g.add_argument("--noise-correlation", choices=_CORRELATION, default=d.correlation,
                   help="input noise correlation: bundled COSMOS function or estimated per stamp")
    if not any("--seed" in a.option_strings for a in parser._actions):
        g.add_argument("--seed", type=int, default=0, help="run seed for all random streams")


def noise_config_from_args(args: argparse.Namespace) -> NoiseConfig:
    """The :class:`NoiseConfig` of parsed :func:`add_noise_arguments` flags."""
    variance = args.noise_variance
    if args.noise == "white" and variance is None:
        raise ConfigError("--noise white needs --noise-variance")
    return NoiseConfig(
        kind=args.noise,
        variance=float(variance or 0.0),
        sky=float(args.sky),
        gain=float(args.gain),
        dark_variance=float(args.dark_variance),
        realizations=int(args.realizations),
        whiten=bool(args.whiten),
        symmetrize=int(getattr(args, "symmetrize", 0) or 0),
        on_shortfall=args.on_shortfall,
        padding=args.padding,
        correlation=args.noise_correlation,
    )


# --------------------------------------------------------------------------- seeding and realisations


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


# --------------------------------------------------------------------------- correlated input noise


def _check_correlation(correlation, name="correlation") -> np.ndarray:
    xi = np.asarray(correlation, dtype=np.float64)
    if xi.ndim != 2 or xi.shape[0] % 2 == 0 or xi.shape[1] % 2 == 0:
        raise InputError(f"{name} must be a 2-D array of odd sizes (centre = zero lag), got shape {xi.shape}")
    if not np.all(np.isfinite(xi)):
        raise InputError(f"{name} has non-finite values")
    c = (xi.shape[0] // 2, xi.shape[1] // 2)
    if xi[c] <= 0:
        raise InputError(f"{name}: zero-lag value (the variance) must be > 0, got {xi[c]!r}")
    return xi


def cosmos_correlation(variance: float | None = None) -> np.ndarray:
    """The COSMOS F814W noise correlation function, 81 x 81 on the 0.03" grid.

    Parameters
    ----------
    variance : float, optional
        Pixel variance (counts^2, e.g. the catalogue's NOISE_VARIANCE) to scale
        the function to; ``None`` returns it normalised to 1 at zero lag.

    Returns
    -------
    ndarray (81, 81)
        ``xi[dy + 40, dx + 40]``; point-symmetrised (the file is symmetric to
        rounding), its power spectrum is positive at all wavenumbers.
    """
    from astropy.io import fits

    try:
        xi = np.asarray(fits.getdata(COSMOS_CF_PATH), dtype=np.float64)
    except OSError as exc:  # pragma: no cover - package data missing
        from .errors import DataError
        raise DataError(f"cannot read the COSMOS correlation function {COSMOS_CF_PATH}: {exc}") from exc
    xi = 0.5 * (xi + xi[::-1, ::-1])
    xi = xi / xi[xi.shape[0] // 2, xi.shape[1] // 2]
    if variance is not None:
        if not (math.isfinite(variance) and variance > 0):
            raise InputError(f"cosmos_correlation: variance must be finite and > 0, got {variance!r}")
        xi = xi * float(variance)
    return xi


def _fast_size(n: int) -> int:
    from scipy.fft import next_fast_len
    return int(next_fast_len(int(n), real=True))


def correlated_noise(shape, correlation, rng: np.random.Generator, variance: float | None = None) -> np.ndarray:
    """A stationary Gaussian field with the given correlation function.

    Circulant embedding: on a periodic ``L x L`` grid with ``L >= n + c`` (``c``
    the correlation's half-width) the wrapped correlation function is the exact
    covariance of ``ifft(sqrt(P) fft(white))``, ``P`` its (real, non-negative)
    DFT; the crop to ``shape`` then has covariance ``xi`` exactly at all lags.
    Negative ``P`` (a correlation function that is not positive definite) is
    clipped to 0, which changes the covariance slightly.

    Parameters
    ----------
    shape : (ny, nx)
    correlation : ndarray (odd, odd)
        ``xi[dy + cy, dx + cx]`` in counts^2, point-symmetric.
    rng : numpy.random.Generator
    variance : float, optional
        Rescale ``xi`` so that ``xi(0) = variance``.

    Returns
    -------
    ndarray shape, float64
    """
    xi = _check_correlation(correlation)
    if variance is not None:
        xi = xi * (float(variance) / xi[xi.shape[0] // 2, xi.shape[1] // 2])
    ny, nx = (int(shape[0]), int(shape[1]))
    cy, cx = xi.shape[0] // 2, xi.shape[1] // 2
    Ly, Lx = _fast_size(max(ny + cy + 1, 2 * cy + 1)), _fast_size(max(nx + cx + 1, 2 * cx + 1))
    wrapped = np.zeros((Ly, Lx))
    wrapped[: xi.shape[0], : xi.shape[1]] = xi
    wrapped = np.roll(wrapped, (-cy, -cx), axis=(0, 1))
    P = np.clip(np.fft.rfft2(wrapped).real, 0.0, None)
    white = rng.standard_normal((Ly, Lx))
    field = np.fft.irfft2(np.sqrt(P) * np.fft.rfft2(white), s=(Ly, Lx))
    return field[:ny, :nx]


def correlation_from_pixels(image, mask=None, *, max_lag: int = 10, clip: float = 3.0,
                            grow: int = 3) -> np.ndarray:
    """Estimate a noise correlation function from a stamp's empty pixels.

    ``xi(d) = sum_x m(x) m(x+d) I(x) I(x+d) / sum_x m(x) m(x+d)`` (the mean is
    not subtracted: stamps are sky-subtracted), computed with FFTs, for
    ``|dx|, |dy| <= max_lag``; point-symmetrised.

    Parameters
    ----------
    image : ndarray (ny, nx)
        Counts; sky-subtracted.
    mask : bool ndarray (ny, nx), optional
        True for pixels that hold only noise.  Default: pixels not within
        ``grow`` pixels of any pixel above ``clip`` robust sigma (MAD) of the
        stamp.
    max_lag : int
        Half-width of the returned function.

    Returns
    -------
    ndarray (2 max_lag + 1, 2 max_lag + 1)
        counts^2; lags with no pixel pairs are 0.
    """
    img = np.asarray(image, dtype=np.float64)
    if img.ndim != 2 or not np.all(np.isfinite(img)):
        raise InputError("correlation_from_pixels: image must be a finite 2-D array")
    if mask is None:
        sigma = 1.4826 * np.median(np.abs(img - np.median(img)))
        source = img > clip * sigma
        if grow > 0 and source.any():
            from scipy.ndimage import binary_dilation
            source = binary_dilation(source, iterations=int(grow))
        mask = ~source
    mask = np.asarray(mask, dtype=bool)
    if mask.shape != img.shape:
        raise InputError(f"correlation_from_pixels: mask shape {mask.shape} != image shape {img.shape}")
    if mask.sum() < 100:
        raise InputError(f"correlation_from_pixels: only {int(mask.sum())} empty pixels, too few to estimate "
                         "a correlation function")
    ny, nx = img.shape
    Ly, Lx = _fast_size(ny + max_lag + 1), _fast_size(nx + max_lag + 1)
    m = np.zeros((Ly, Lx)); m[:ny, :nx] = mask
    v = np.zeros((Ly, Lx)); v[:ny, :nx] = img * mask
    Fm, Fv = np.fft.rfft2(m), np.fft.rfft2(v)
    num = np.fft.irfft2(np.abs(Fv) ** 2, s=(Ly, Lx))
    den = np.fft.irfft2(np.abs(Fm) ** 2, s=(Ly, Lx))
    lags = np.arange(-max_lag, max_lag + 1)
    num = num[np.ix_(lags % Ly, lags % Lx)]
    den = np.rint(den[np.ix_(lags % Ly, lags % Lx)])
    xi = np.where(den > 0, num / np.where(den > 0, den, 1.0), 0.0)
    return 0.5 * (xi + xi[::-1, ::-1])


def pad_with_noise(image, size: int, correlation, variance: float | None, rng: np.random.Generator) -> np.ndarray:
    """Pad a stamp to ``size x size`` with a noise field of its own statistics.

    The stamp is placed with its centre pixel (index n//2) at ``size//2``; the
    pixels outside it are a stationary Gaussian field with the given
    correlation function (independent of the stamp's own noise, so there is
    no correlation across the stamp's border).

    Parameters
    ----------
    image : ndarray (ny, nx)
        The stamp (counts), ``ny, nx <= size``.
    size : int
        Output size (the kernel's input size N_C).
    correlation : ndarray (odd, odd) or None
        Correlation function on the stamp's grid (e.g.
        :func:`cosmos_correlation`); ``None`` estimates it from the stamp's
        empty pixels (:func:`correlation_from_pixels`).
    variance : float or None
        Rescale the correlation function so its zero lag is this variance (the
        galaxy's NOISE_VARIANCE); ``None`` uses it as given.
    rng : numpy.random.Generator

    Returns
    -------
    ndarray (size, size) float64
    """
    img = np.asarray(image, dtype=np.float64)
    if img.ndim != 2:
        raise InputError(f"pad_with_noise: image must be 2-D, got shape {img.shape}")
    ny, nx = img.shape
    size = int(size)
    if ny > size or nx > size:
        raise InputError(f"pad_with_noise: stamp {ny}x{nx} is larger than the padded size {size}")
    if correlation is None:
        correlation = correlation_from_pixels(img)
    out = correlated_noise((size, size), correlation, rng, variance=variance)
    y0, x0 = size // 2 - ny // 2, size // 2 - nx // 2
    out[y0:y0 + ny, x0:x0 + nx] = img
    return out


# --------------------------------------------------------------------------- propagation


def correlation_power(correlation, qx, qy, n_input=None, *, chunk: int = 8192) -> np.ndarray:
    """DTFT of a correlation function at arbitrary frequencies.

    ``P(q) = sum_d xi(d) w(d) cos(qx dx + qy dy)`` with ``w = 1`` or, given
    ``n_input = (ny, nx)``, the triangle weights ``(1 - |dx|/nx)_+ (1 - |dy|/ny)_+``
    that make ``n_x n_y P(q)`` the *exact* expectation of ``|DTFT[N](q)|^2`` for
    stationary noise ``N`` with covariance ``xi`` on an ``ny x nx`` stamp
    (the number of pixel pairs at lag d is ``(nx - |dx|)(ny - |dy|)``).

    Parameters
    ----------
    correlation : ndarray (odd, odd)
    qx, qy : ndarray (...)
        Radians per pixel of the correlation function's grid.
    n_input : int or (int, int), optional

    Returns
    -------
    ndarray (...) float64
    """
    xi = _check_correlation(correlation)
    qx, qy = np.broadcast_arrays(np.asarray(qx, dtype=np.float64), np.asarray(qy, dtype=np.float64))
    cy, cx = xi.shape[0] // 2, xi.shape[1] // 2
    dy = np.arange(-cy, cy + 1, dtype=np.float64)
    dx = np.arange(-cx, cx + 1, dtype=np.float64)
    if n_input is not None:
        nyi, nxi = (n_input, n_input) if np.ndim(n_input) == 0 else tuple(n_input)
        xi = xi * np.clip(1 - np.abs(dy) / nyi, 0, None)[:, None] * np.clip(1 - np.abs(dx) / nxi, 0, None)[None, :]
        keep_y, keep_x = np.abs(dy) < nyi, np.abs(dx) < nxi
        xi, dy, dx = xi[np.ix_(keep_y, keep_x)], dy[keep_y], dx[keep_x]
    fx, fy = qx.ravel(), qy.ravel()
    if fx.size == 0:
        return np.zeros(qx.shape)
    try:
        import finufft
    except ImportError:  # pragma: no cover - finufft is a dependency of the kernel
        finufft = None
    if finufft is not None and fx.size > 64:
        # type-2 NUFFT: xi's lags are the centred modes (odd sizes), the points fold into [-pi, pi)
        fold = lambda v: np.remainder(v + np.pi, 2 * np.pi) - np.pi  # noqa: E731
        out = finufft.nufft2d2(fold(fy), fold(fx), np.ascontiguousarray(xi, dtype=np.complex128),
                               eps=1e-13, isign=-1, nthreads=1).real
        return out.reshape(qx.shape)
    out = np.empty(fx.shape)
    for start in range(0, fx.size, chunk):
        sl = slice(start, start + chunk)
        ey = np.exp(-1j * fy[sl, None] * dy[None, :])
        ex = np.exp(-1j * fx[sl, None] * dx[None, :])
        out[sl] = np.einsum("jx,jx->j", ey @ xi, ex).real
    return out.reshape(qx.shape)


def _shifted_window_sum(q, delta, lags, n):
    """``exp(-i q d) sum_u exp(-i delta u)`` over centred positions u with u, u + d in an n-pixel axis.

    ``u = x' - n//2`` runs over ``[lo, lo + count)`` with ``lo = max(-c, -c - d)``
    and ``count = n - |d|``; a geometric sum, ``count`` where ``delta = 0`` mod
    2 pi.  Shapes: ``q, delta`` (P,), ``lags`` (L,) -> (P, L) complex.
    """
    c = n // 2
    lo = np.maximum(-c, -c - lags)[None, :].astype(np.float64)
    count = np.clip(n - np.abs(lags), 0, None)[None, :].astype(np.float64)
    q, delta = q[:, None], delta[:, None]
    phase0 = q * lags[None, :] + delta * lo            # angle of the first term (times -1)
    phase1 = phase0 + delta * count                    # angle one past the last term
    denom = 1.0 - np.exp(-1j * delta)
    small = np.abs(denom) < 1e-9
    num = (np.cos(phase0) - np.cos(phase1)) - 1j * (np.sin(phase0) - np.sin(phase1))
    geo = num / np.where(small, 1.0, denom)
    flat = count * (np.cos(phase0) - 1j * np.sin(phase0))
    return np.where(small, flat, geo)


def cross_power(correlation, qx_a, qy_a, qx_b, qy_b, n_input, *, chunk: int = 4096) -> np.ndarray:
    """``E[DTFT[N](q_a) conj(DTFT[N](q_b))]`` for stationary noise on a finite stamp, exactly.

    With ``d = x - x'`` and ``u = x' - c``:
    ``sum_d xi(d) exp(-i q_a.d) prod_axes sum_u exp(-i (q_a - q_b) u)``, the inner
    sums running over the positions where both pixels are inside the
    ``ny x nx`` stamp (:func:`_shifted_window_sum`).  For ``q_a = q_b`` this is
    ``ny nx`` times :func:`correlation_power` with triangle weights.

    Parameters
    ----------
    correlation : ndarray (odd, odd)
    qx_a, qy_a, qx_b, qy_b : ndarray (P,)
        Radians per input pixel.
    n_input : int or (int, int)

    Returns
    -------
    ndarray (P,) complex, counts^2
    """
    xi = _check_correlation(correlation)
    nyi, nxi = (int(n_input), int(n_input)) if np.ndim(n_input) == 0 else (int(n_input[0]), int(n_input[1]))
    cy, cx = xi.shape[0] // 2, xi.shape[1] // 2
    dy, dx = np.arange(-cy, cy + 1, dtype=np.float64), np.arange(-cx, cx + 1, dtype=np.float64)
    keep_y, keep_x = np.abs(dy) < nyi, np.abs(dx) < nxi
    xi, dy, dx = xi[np.ix_(keep_y, keep_x)], dy[keep_y], dx[keep_x]
    qxa, qya, qxb, qyb = (np.asarray(v, dtype=np.float64).ravel() for v in (qx_a, qy_a, qx_b, qy_b))
    out = np.empty(qxa.shape, complex)
    for start in range(0, qxa.size, chunk):
        sl = slice(start, start + chunk)
        ey = _shifted_window_sum(qya[sl], qya[sl] - qyb[sl], dy, nyi)
        ex = _shifted_window_sum(qxa[sl], qxa[sl] - qxb[sl], dx, nxi)
        out[sl] = np.einsum("jx,jx->j", ey @ xi, ex)
    return out


#: terms with |T_a|^2 below this fraction of max |T|^2 are left out of the propagated power
TRANSFER_NEGLIGIBLE = 1e-12
#: alias cross terms whose upper bound is below this fraction of the peak power are left out
CROSS_TERM_NEGLIGIBLE = 1e-9


def _area_factor(qx, qy) -> np.ndarray:
    """Input pixels per output pixel, ``1 / |det dq/dk|``, from the frequency grid of one alias.

    ``q = B k`` is linear in the output frequency ``k`` (radians per output
    pixel); ``B = A^(-T) / R_pix``, so the factor is ``R_pix^2 |det A|``.
    Shapes (..., M, M//2+1) -> (...).
    """
    M = qx.shape[-2]
    if qx.shape[-1] < 2 or M < 2:
        raise InputError("propagated_noise_power: the output grid must be at least 2 x 2")
    step = 2.0 * np.pi / M
    bxx = (qx[..., 0, 1] - qx[..., 0, 0]) / step
    byx = (qy[..., 0, 1] - qy[..., 0, 0]) / step
    bxy = (qx[..., 1, 0] - qx[..., 0, 0]) / step
    byy = (qy[..., 1, 0] - qy[..., 0, 0]) / step
    return 1.0 / np.abs(bxx * byy - bxy * byx)


def propagated_noise_power(correlation, T, qx, qy, n_input=None, *, flux_scale=1.0,
                           aliased: bool = True) -> np.ndarray:
    """Expected output noise power of the input's correlated noise, per variant.

    The kernel is linear (``shera_dask.kernel.transfer_function``): on the
    grid of ``T`` (M x M), ``F(k) = rfft2(ifftshift(out))(k) = sum_a T_a(k)
    D(q_a(k))`` with ``D`` the input's DTFT and ``a`` the aliases of the
    target PSF.

    ``n_input=None`` (the usual case): stationary input noise covering the
    output footprint (noise padding).  The output noise is then stationary
    with the spectral density (DTFT of its correlation function, output
    counts^2)

        ``P_out(k) = R_pix^2 |det A| sum_a |T_a(k)|^2 P_in(q_a(k))``,

    ``P_in`` the DTFT of ``xi`` (:func:`correlation_power`), ``R_pix^2 |det
    A|`` the input pixels per output pixel (from the q grid).  Alias cross
    terms vanish for infinite noise (``q_a != q_b`` mod 2 pi for non-integer
    pixel ratios).  Returned is ``M^2 P_out(k)``, the power a periodic M x M
    image of this noise has, which is what whitening must top up
    (:func:`whitening_noise`) and whose mean over k is the pixel variance.  A
    finite M x M cut-out of the noise (the kernel's output stamp) has the
    slightly smoother ``E|F|^2`` of :func:`cropped_noise_power`.

    ``n_input=(ny, nx)``: noise only on an ``ny x nx`` input stamp, and the
    output *is* the periodic M x M grid of ``T`` (no cut-out).  Returned is
    the exact ``E|F(k)|^2 = sum_{a,b} T_a T_b^* E[D(q_a) D(q_b)^*]``: the
    diagonal ``ny nx P_w(q)`` (triangle weights) and the finite-stamp alias
    cross terms (:func:`cross_power`); terms below ``TRANSFER_NEGLIGIBLE`` /
    ``CROSS_TERM_NEGLIGIBLE`` of the peak are skipped.

    Assumptions: ``xi`` is the covariance of the input noise on the input
    grid, stationary, with no power beyond its lags.  Only ``E|F(k)|^2`` at
    each k is computed, not the covariance between different k.

    Parameters
    ----------
    correlation : ndarray (odd, odd)
        Input correlation function (counts^2 of the input image).
    T : complex ndarray (..., A, M, M//2+1), or (..., M, M//2+1) with ``aliased=False``
        Transfer function; leading dims = variants, A = aliases.
    qx, qy : ndarray, same shape as ``T``
        Input-grid frequencies, radians per input pixel.
    n_input : None or int or (int, int)
        See above.
    flux_scale : float or ndarray (...)
        Factor applied to the output after the kernel (flux normalisation),
        if ``T`` does not include it.
    aliased : bool
        ``T`` has the alias axis at -3 (the kernel's current form).

    Returns
    -------
    ndarray (..., M, M//2+1) float64, output counts^2.
    """
    T = np.asarray(T)
    qx, qy = np.asarray(qx, dtype=np.float64), np.asarray(qy, dtype=np.float64)
    if T.shape != qx.shape or T.shape != qy.shape:
        raise InputError(f"propagated_noise_power: T {T.shape}, qx {qx.shape}, qy {qy.shape} differ in shape")
    if not aliased:
        T, qx, qy = T[..., None, :, :], qx[..., None, :, :], qy[..., None, :, :]
    if T.ndim < 3:
        raise InputError(f"propagated_noise_power: T must be (..., A, M, M//2+1), got {T.shape}")
    M = T.shape[-2]
    A = T.shape[-3]
    absT = np.abs(T)
    use = absT ** 2 > TRANSFER_NEGLIGIBLE * float(np.max(absT)) ** 2
    scale = np.asarray(flux_scale, dtype=np.float64)[..., None, None] ** 2
    if n_input is None:
        t2P = np.zeros(T.shape)
        t2P[use] = absT[use] ** 2 * correlation_power(correlation, qx[use], qy[use])
        area = _area_factor(qx[..., 0, :, :], qy[..., 0, :, :])[..., None, None]
        return scale * np.clip(M ** 2 * area * t2P.sum(axis=-3), 0.0, None)

    nyi, nxi = (n_input, n_input) if np.ndim(n_input) == 0 else tuple(n_input)
    t2P = np.zeros(T.shape)
    t2P[use] = absT[use] ** 2 * (nyi * nxi) * correlation_power(correlation, qx[use], qy[use], (nyi, nxi))
    power = t2P.sum(axis=-3)
    if A > 1:
        # cross terms between aliases, skipped where a bound on them is negligible:
        # |E[D_a D_b^*]| <= sum|xi| prod_axes min(n, 1/|sin(delta/2)|)
        floor = CROSS_TERM_NEGLIGIBLE * float(power.max())
        abs_xi = float(np.abs(_check_correlation(correlation)).sum())

        def window_bound(delta, n):
            with np.errstate(divide="ignore"):
                return np.minimum(n, 1.0 / np.abs(np.sin(0.5 * delta)))

        for a in range(A):
            for b in range(a + 1, A):
                ta, tb = absT[..., a, :, :], absT[..., b, :, :]
                bound = 2.0 * ta * tb * abs_xi
                bound = bound * window_bound(qy[..., a, :, :] - qy[..., b, :, :], nyi)
                bound = bound * window_bound(qx[..., a, :, :] - qx[..., b, :, :], nxi)
                sel = bound > floor
                if not sel.any():
                    continue
                c = cross_power(correlation, qx[..., a, :, :][sel], qy[..., a, :, :][sel],
                                qx[..., b, :, :][sel], qy[..., b, :, :][sel], (nyi, nxi))
                power[sel] += 2.0 * np.real(T[..., a, :, :][sel] * np.conj(T[..., b, :, :][sel]) * c)
    return scale * np.clip(power, 0.0, None)


def cropped_noise_power(output_correlation_function, size: int) -> np.ndarray:
    """Expected ``|rfft2(ifftshift(cut))|^2`` of a ``size x size`` cut-out of stationary noise.

    ``E|F(k)|^2 = sum_d xi(d) (size - |dx|)(size - |dy|) exp(-i k.d)`` over
    ``|dx|, |dy| < size``: the cut-out is not periodic, so this is the
    periodic power ``size^2 P(k)`` smoothed by a Fejer kernel.  The kernel's
    output stamps are such cut-outs of a larger internal grid.

    Parameters
    ----------
    output_correlation_function : ndarray (L, L)
        Stationary correlation function, zero lag at index L//2 (e.g.
        :func:`output_correlation` of the power on a grid several times
        larger than ``size``, so that it does not wrap), ``L >= 2 size - 1``.
    size : int

    Returns
    -------
    ndarray (..., size, size//2+1)
    """
    xi = np.asarray(output_correlation_function, dtype=np.float64)
    L = xi.shape[-1]
    if xi.shape[-2] != L or L < 2 * size - 1:
        raise InputError(f"cropped_noise_power: need a square correlation function of side >= {2 * size - 1}, "
                         f"got {xi.shape[-2:]}")
    c = L // 2
    lags = np.arange(-(size - 1), size)
    w = (size - np.abs(lags)).astype(np.float64)
    sub = xi[..., c + lags[:, None], c + lags[None, :]] * w[:, None] * w[None, :]
    # fold the lags onto the size-periodic DFT grid (e^{-ikd} is size-periodic on it)
    fold = (np.mod(lags, size)[None, :] == np.arange(size)[:, None]).astype(np.float64)  # (size, 2 size - 1)
    folded = fold @ sub @ fold.T
    return np.fft.rfft2(folded, axes=(-2, -1)).real


def rfft_weights(size: int) -> np.ndarray:
    """Multiplicity of each rfft2 column in the full 2-D spectrum, shape (size//2+1,).

    Summing ``w * X`` over the rfft half-plane equals summing the Hermitian
    full spectrum (1 for column 0 and, for even sizes, the Nyquist column; 2
    otherwise).
    """
    w = np.full(size // 2 + 1, 2.0)
    w[0] = 1.0
    if size % 2 == 0:
        w[-1] = 1.0
    return w


def output_correlation(power, size: int | None = None) -> np.ndarray:
    """Pixel-averaged output correlation function from an output power spectrum.

    ``xi_out(d) = M^-2 sum_x E[o(x) o(x+d)]`` (circular) ``= irfft2(power) / M^2``.

    Parameters
    ----------
    power : ndarray (..., M, M//2+1)
        Expected ``|rfft2|^2`` (:func:`propagated_noise_power`).
    size : int, optional
        M (needed when it is odd: the rfft shape does not tell).

    Returns
    -------
    ndarray (..., M, M), centred (zero lag at index M//2), counts^2.
    """
    power = np.asarray(power, dtype=np.float64)
    M = power.shape[-2] if size is None else int(size)
    xi = np.fft.irfft2(power, s=(M, M), axes=(-2, -1)) / M ** 2
    return np.fft.fftshift(xi, axes=(-2, -1))


def noise_summary(power, size: int | None = None) -> dict:
    """Small per-variant summary of an output noise power spectrum, for the store.

    Returns
    -------
    dict of ndarray (...)
        ``noise_variance``: mean per-pixel variance of the propagated noise
        (counts^2; Parseval, ``sum_k power / M^4`` over the full spectrum);
        ``noise_power_max``: ``max_k power / M^2``, the smallest white
        variance it can be whitened to (counts^2);
        ``noise_power_min``: ``min_k power / M^2`` (counts^2).
    """
    power = np.asarray(power, dtype=np.float64)
    M = power.shape[-2] if size is None else int(size)
    w = rfft_weights(M)
    density = power / M ** 2
    return {
        "noise_variance": (density * w).sum(axis=(-2, -1)) / M ** 2,
        "noise_power_max": density.max(axis=(-2, -1)),
        "noise_power_min": density.min(axis=(-2, -1)),
    }


# --------------------------------------------------------------------------- whitening


def whitening_shortfall(propagated_power, target_variance, *, check: bool = False) -> np.ndarray:
    """How far the propagated noise exceeds white noise of ``target_variance``.

    Returns
    -------
    ndarray (...)
        ``max_k power/M^2 - target_variance`` per variant (counts^2); > 0 means
        whitening to ``target_variance`` is impossible.

    Raises
    ------
    InputError
        With ``check=True``, if any variant has a positive shortfall; the
        message gives the largest one, the variant and the wavenumber.
    """
    power = np.asarray(propagated_power, dtype=np.float64)
    M = power.shape[-2]
    density = power / M ** 2
    short = density.max(axis=(-2, -1)) - float(target_variance)
    if check and np.any(short > 0):
        worst = np.unravel_index(np.argmax(density - float(target_variance)), density.shape)
        ky, kx = worst[-2], worst[-1]
        ky_signed = ky if ky <= M // 2 else ky - M
        raise InputError(
            f"cannot whiten to variance {float(target_variance):.6g}: the propagated input noise exceeds it by "
            f"up to {float(short.max()):.6g} counts^2 (spectral density {float(density[worst]):.6g}) at output "
            f"wavenumber (kx, ky) = ({kx}, {ky_signed}) x 2pi/{M} rad/pixel"
            + (f", variant {tuple(int(i) for i in worst[:-2])}" if len(worst) > 2 else "")
            + "; request a variance of at least "
            f"{float(density.max()):.6g} or flag the galaxy (noise.on_shortfall: flag)")
    return short


def whitening_noise(propagated_power, target_variance: float, rng: np.random.Generator, *,
                    on_shortfall: str = "raise") -> np.ndarray:
    """The noise field that tops propagated noise up to white noise.

    A stationary Gaussian field whose power is ``M^2 target_variance -
    propagated_power``: added to an image holding the propagated noise, the
    total noise has the flat power ``M^2 target_variance`` of white noise of
    that variance (per-pixel variance ``target_variance`` on average).

    Whitening acts on the power spectrum only.  It makes stationary noise
    white; noise that fills only part of the output stamp (an input stamp
    zero padded to less than the output footprint) stays non-stationary and
    keeps a coherent part in its k-k covariance: pad with noise
    (``noise.padding: noise``) when whitening.

    Parameters
    ----------
    propagated_power : ndarray (..., M, M//2+1)
        Expected output power (:func:`propagated_noise_power`), counts^2.
    target_variance : float
        Requested white-noise variance per output pixel, counts^2.
    rng : numpy.random.Generator
    on_shortfall : {"raise", "flag"}
        Where the requested level is below the propagated power: raise
        :class:`InputError` with the largest shortfall, or add nothing at
        those wavenumbers (the caller flags the galaxy with
        :func:`whitening_shortfall`).

    Returns
    -------
    ndarray (..., M, M) float64
        Real-space field, counts (square output grids only).
    """
    power = _checked_power(propagated_power, on_shortfall, "whitening_noise")
    M = power.shape[-2]
    if on_shortfall == "raise":
        whitening_shortfall(power, target_variance, check=True)
    topup = np.clip(float(target_variance) - power / M ** 2, 0.0, None)  # spectral density, counts^2
    return _gaussian_field(topup, rng)


def _checked_power(propagated_power, on_shortfall: str, caller: str) -> np.ndarray:
    """The propagated power as float64 (..., M, M//2+1) of a square grid; checks ``on_shortfall``."""
    power = np.asarray(propagated_power, dtype=np.float64)
    M = power.shape[-2]
    if power.shape[-1] != M // 2 + 1:
        raise InputError(f"{caller}: power shape {power.shape} is not an rfft2 of a square grid")
    if on_shortfall not in _SHORTFALL:
        raise InputError(f"{caller}: on_shortfall must be one of {_SHORTFALL}, got {on_shortfall!r}")
    return power


def _gaussian_field(density, rng: np.random.Generator) -> np.ndarray:
    """Stationary periodic Gaussian field (..., M, M) of spectral density ``density`` (..., M, M//2+1), counts^2."""
    M = density.shape[-2]
    white = rng.standard_normal(density.shape[:-1] + (M,))
    return np.fft.irfft2(np.sqrt(density) * np.fft.rfft2(white, axes=(-2, -1)), s=(M, M), axes=(-2, -1))


# --------------------------------------------------------------------------- symmetrization


def _check_order(order) -> int:
    if isinstance(order, bool) or not isinstance(order, (int, np.integer)) or order < 4 or order % 2:
        raise InputError(f"symmetrization order must be an even integer >= 4, got {order!r}")
    return int(order)


def _full_plane(power, M: int) -> np.ndarray:
    """The full (..., M, M) spectrum of an rfft2 half-plane (..., M, M//2+1) of a real field: P(-k) = P(k)."""
    full = np.empty(power.shape[:-1] + (M,))
    h = M // 2 + 1
    full[..., :h] = power
    kx = np.arange(h, M)
    full[..., kx] = power[..., (-np.arange(M) % M)[:, None], (M - kx)[None, :]]
    return full


def _periodic_bilinear(full, fy, fx) -> np.ndarray:
    """Bilinear interpolation of a periodic (..., M, M) grid at fractional indices (fy, fx) (any shape)."""
    M = full.shape[-1]
    y0, x0 = np.floor(fy), np.floor(fx)
    ty, tx = fy - y0, fx - x0
    y0, x0 = y0.astype(int) % M, x0.astype(int) % M
    y1, x1 = (y0 + 1) % M, (x0 + 1) % M
    return ((1 - ty) * (1 - tx) * full[..., y0, x0] + (1 - ty) * tx * full[..., y0, x1]
            + ty * (1 - tx) * full[..., y1, x0] + ty * tx * full[..., y1, x1])


def symmetrized_power(propagated_power, order: int) -> np.ndarray:
    """The smallest N-fold symmetric power at or above the propagated noise power.

    At every output frequency ``k`` the result is the largest propagated power
    over the members of ``k``'s orbit under the rotations by ``2 pi j / N``
    (j = 0..N-1) that lie in the band of the grid (``|kx|, |ky| <= pi``).
    The orbit's in-band members share one value, so the power is unchanged by
    every rotation of the group that keeps a frequency in the band.  The
    correlation function of real noise is always symmetric under 180 degrees
    (``P(-k) = P(k)``), hence N even: rotations by ``pi + theta`` add nothing to
    rotations by ``theta``.

    What is exact: the rotations by multiples of 90 degrees map the DFT grid
    onto itself (and the band, the square, onto itself; for even M the Nyquist
    row and column onto each other, as the periodic grid identifies +pi with
    -pi), so for ``N = 4`` the result is exactly 4-fold symmetric on the grid,
    and for N divisible by 4 the 90-degree part of the group is exact.  No other
    rotation maps grid frequencies onto grid frequencies: the propagated power
    at those rotated frequencies is interpolated bilinearly from the grid
    (accurate where the power varies slowly over a grid spacing 2 pi / M), and
    in the corners of the band (``|k| > pi``) some rotated copies leave the band
    and are not part of the orbit there.

    Parameters
    ----------
    propagated_power : ndarray (..., M, M//2+1)
        Expected output power (:func:`propagated_noise_power`), counts^2.
    order : int
        N, even, >= 4.

    Returns
    -------
    ndarray (..., M, M//2+1), >= ``propagated_power`` everywhere.
    """
    order = _check_order(order)
    power = np.asarray(propagated_power, dtype=np.float64)
    M = power.shape[-2]
    if power.ndim < 2 or power.shape[-1] != M // 2 + 1:
        raise InputError(f"symmetrized_power: power shape {power.shape} is not an rfft2 of a square grid")
    full = _full_plane(power, M)
    fy = np.fft.fftfreq(M, 1.0 / M)[:, None] * np.ones((1, M // 2 + 1))    # signed, grid units
    fx = np.arange(M // 2 + 1, dtype=float)[None, :] * np.ones((M, 1))
    out = power.copy()
    for j in range(1, order // 2):
        if (4 * j) % order == 0:   # a multiple of 90 degrees: an exact grid permutation
            quarter = (4 * j) // order
            ry, rx = fy, fx
            for _ in range(quarter):
                ry, rx = rx, -ry
            val = full[..., np.rint(ry).astype(int) % M, np.rint(rx).astype(int) % M]
            out = np.maximum(out, val)
            continue
        th = 2.0 * np.pi * j / order
        rx = fx * np.cos(th) - fy * np.sin(th)
        ry = fx * np.sin(th) + fy * np.cos(th)
        inband = (np.abs(rx) <= M / 2 + 1e-9) & (np.abs(ry) <= M / 2 + 1e-9)
        out = np.where(inband, np.maximum(out, _periodic_bilinear(full, ry, rx)), out)
    return out


def symmetrization_shortfall(propagated_power, order: int, target_variance, *, check: bool = False) -> np.ndarray:
    """How far N-fold symmetrized propagated noise exceeds the requested variance.

    Returns
    -------
    ndarray (...)
        Per-pixel variance of the symmetrized noise (:func:`symmetrized_power`,
        mean over k of ``power / M^2``) minus ``target_variance`` (counts^2); > 0
        means the symmetrized noise alone is noisier than requested.

    Raises
    ------
    InputError
        With ``check=True``, if any variant has a positive shortfall.
    """
    sym = symmetrized_power(propagated_power, order)
    var = noise_summary(sym)["noise_variance"]
    short = var - float(target_variance)
    if check and np.any(short > 0):
        worst = np.unravel_index(np.argmax(short), short.shape) if short.ndim else ()
        raise InputError(
            f"cannot symmetrize ({order}-fold) at variance {float(target_variance):.6g}: the symmetrized "
            f"propagated input noise has variance {float(np.max(var)):.6g} counts^2"
            + (f" (variant {tuple(int(i) for i in worst)})" if worst else "")
            + f"; request a variance of at least {float(np.max(var)):.6g} or flag the galaxy "
            "(noise.on_shortfall: flag)")
    return short


def symmetrizing_noise(propagated_power, order: int, target_variance: float, rng: np.random.Generator, *,
                       on_shortfall: str = "raise") -> np.ndarray:
    """The noise field that makes propagated noise N-fold symmetric at a given per-pixel variance.

    A stationary Gaussian field of power ``symmetrized_power - propagated_power``
    (the least noise that makes the total N-fold symmetric) plus white noise of
    variance ``target_variance - v_sym`` (``v_sym`` the per-pixel variance of
    the symmetrized noise): added to an image holding the propagated noise, the
    total noise power is ``symmetrized_power + M^2 (target_variance - v_sym)``,
    N-fold symmetric (not white) with mean per-pixel variance
    ``target_variance``.  The cheaper alternative to :func:`whitening_noise`:
    it adds only ``v_sym - v_prop`` where whitening adds ``max_k P/M^2 - v_prop``.

    Like whitening this acts on the power spectrum only (pad with noise).  The
    kernel's output stamp is a cut-out of its larger internal grid: there the
    propagated noise keeps its stationary correlation function, and the added
    field (periodic on the stamp) adds its own, so the total correlation
    function at lag d is N-fold symmetric up to the propagated correlation
    beyond ``M - |d|`` (the periodic power's wrap-around).  The squared DFT of a
    finite cut-out is the Fejer-smoothed power (:func:`cropped_noise_power`),
    which is not symmetric where the propagated power changes over 2 pi / M;
    the tests therefore check the symmetry on the correlation function.

    Parameters
    ----------
    propagated_power : ndarray (..., M, M//2+1)
        Expected output power (:func:`propagated_noise_power`), counts^2.
    order : int
        N, even, >= 4 (:func:`symmetrized_power` says what is exact).
    target_variance : float
        Requested per-pixel variance of the total background noise, counts^2.
    rng : numpy.random.Generator
    on_shortfall : {"raise", "flag"}
        Where ``v_sym > target_variance``: raise :class:`InputError`, or add
        the symmetrizing part only (the noise is symmetric and noisier than
        requested; the caller flags the galaxy with :func:`symmetrization_shortfall`).

    Returns
    -------
    ndarray (..., M, M) float64
        Real-space field, counts.
    """
    power = _checked_power(propagated_power, on_shortfall, "symmetrizing_noise")
    M = power.shape[-2]
    sym = symmetrized_power(power, order)
    short = noise_summary(sym)["noise_variance"] - float(target_variance)
    if on_shortfall == "raise" and np.any(short > 0):
        symmetrization_shortfall(power, order, target_variance, check=True)   # raises with the message
    white_part = np.clip(-short, 0.0, None)[..., None, None]
    added = np.clip(sym - power, 0.0, None) / M ** 2 + white_part     # spectral density, counts^2
    return _gaussian_field(added, rng)


# --------------------------------------------------------------------------- section 8.5 test


def noise_field_through_transfer(field, T, qx, qy, *, size: int | None = None, aliased: bool = True,
                                 eps: float = 1e-13, negligible: float = 1e-12, batch: int = 32) -> np.ndarray:
    """Run an input-grid noise field through a linear kernel given as (T, qx, qy).

    ``out = fftshift(irfft2(sum_a T_a * DTFT[field](q_a)))`` with the DTFT's origin at
    the field's centre pixel (finufft type 2, requested accuracy 1e-13, as the
    kernel's own DTFT).

    Parameters
    ----------
    field : ndarray (..., ny, nx)
        Input stamps (e.g. pure COSMOS noise).
    T, qx, qy : ndarray (V..., A, G, G//2+1)
        As returned by ``shera_dask.kernel.transfer_function`` (A aliases);
        with ``aliased=False`` no alias axis.
    size : int, optional
        Cut the central ``size x size`` stamp (from index ``G//2 - size//2``)
        out of the periodic G-grid result, as ``kernel.reconvolve`` does with
        ``G = kernel.internal_grid_size(...)``.
    eps : float
        Requested accuracy of the NUFFT.
    negligible : float
        Frequencies where ``|T| <= negligible * max|T|`` are left out.
    batch : int
        Stamps per NUFFT call (bounds the memory).

    Returns
    -------
    ndarray (..., V..., M, M), M = size or G
    """
    import finufft

    field = np.asarray(field, dtype=np.float64)
    T = np.asarray(T)
    if not aliased:
        T, qx, qy = T[..., None, :, :], np.asarray(qx)[..., None, :, :], np.asarray(qy)[..., None, :, :]
    M = T.shape[-2]
    lead = field.shape[:-2]
    flat = field.reshape((-1,) + field.shape[-2:]).astype(np.complex128)
    # alias axis first, so that each alias's selected points are contiguous in the NUFFT output
    T = np.moveaxis(T, -3, 0)
    qx = np.moveaxis(np.asarray(qx, dtype=np.float64), -3, 0)
    qy = np.moveaxis(np.asarray(qy, dtype=np.float64), -3, 0)
    absT = np.abs(T)
    sel = absT > negligible * float(absT.max()) if absT.size else absT.astype(bool)
    # fold into [-pi, pi) (the DTFT is 2 pi periodic); finufft's first mode axis is the
    # stamp's y axis, modes centred (index n//2 = mode 0)
    x = np.remainder(qy[sel] + np.pi, 2 * np.pi) - np.pi
    y = np.remainder(qx[sel] + np.pi, 2 * np.pi) - np.pi
    counts = sel.reshape(sel.shape[0], -1).sum(axis=1)
    bounds = np.concatenate([[0], np.cumsum(counts)])
    side = M if size is None else int(size)
    first = M // 2 - side // 2
    out = np.zeros((flat.shape[0],) + T.shape[1:-2] + (side, side))
    for start in range(0, flat.shape[0] if x.size else 0, batch):
        stack = flat[start:start + batch]
        dtft = finufft.nufft2d2(x, y, stack, eps=eps, isign=-1, nthreads=1).reshape(stack.shape[0], -1)
        spectrum = np.zeros((stack.shape[0],) + T.shape[1:], complex)
        for a in range(T.shape[0]):
            if counts[a]:
                spectrum[:, sel[a]] += T[a][sel[a]] * dtft[:, bounds[a]:bounds[a + 1]]
        full = np.fft.fftshift(np.fft.irfft2(spectrum, s=(M, M), axes=(-2, -1)), axes=(-2, -1))
        out[start:start + batch] = full[..., first:first + side, first:first + side]
    return out.reshape(lead + out.shape[1:])


def cosmos_noise_shear_test(noiseless, noise_fields, psf_images, *, gamma_input: float,
                            noise_fields_opposite=None, measure=None, n_boot: int = 200,
                            seed: int = 0, r2_min: float = 1.0 / 3.0, e_max: float = 2.0,
                            antithetic: bool = True) -> dict:
    """The paper's section 8.5 statistic: shear shift from adding sheared COSMOS noise.

    Pure COSMOS noise stamps, run through the kernel with a shear
    ``(gamma_input, 0)`` at the galaxies' flux normalisation, are added to
    shear-free simulations; the change of the PSF-corrected shear estimate
    (``E:shearest`` with unit weights),
    ``dgamma = mean_g mean_rot(de_corr) / (2 (1 - e_rms^2))``, divided by
    ``gamma_input``, is the coherent part the sheared noise carries
    (paper: ~0.01).  With ``noise_fields_opposite`` (the same input noise
    sheared by ``-gamma_input``) the estimator is the antisymmetric
    ``(e(+) - e(-)) / 2``, which cancels the part of the noise-induced shape
    change that does not depend on the shear and so has a much smaller
    error.  With ``antithetic`` every field ``f`` is also added as ``-f``
    (same distribution for Gaussian noise); averaging the two cancels the
    shape change linear in the noise, whose mean is zero but whose scatter
    would otherwise swamp the second-order, coherent part being measured.

    Parameters
    ----------
    noiseless : sequence over galaxies of ndarray (2, M, M)
        Shear-free simulated images at rotations 0 and 90 degrees (M may
        differ between galaxies).
    noise_fields : sequence over galaxies of ndarray (K, 2, M, M)
        K noise realisations per galaxy, matching ``noiseless`` (whitened or not).
    psf_images : sequence over galaxies of ndarray (P, P), or one ndarray
        Target PSF image for the measurement.
    gamma_input : float
    noise_fields_opposite : like ``noise_fields``, optional
    measure : callable, optional
        ``measure(images, psf) -> dict`` with ``e1_corr, e2_corr, flag``
        (default :func:`shera_dask.measurement.measure_arrays`).
    n_boot : int
        Bootstrap resamplings of the galaxies for the errors.
    r2_min, e_max : float
        Selection on the noiseless images, both rotations (paper section 9):
        resolution ``R2 > r2_min`` and ``|e_corr| < e_max``.  Galaxies with any
        flagged measurement, or any noisy image with ``|e_corr| >= e_max``,
        are dropped too.

    Returns
    -------
    dict
        ``dgamma1_over_gamma``, ``dgamma2_over_gamma`` and their ``_err``,
        ``e_rms`` (noiseless sample), ``n_galaxies``, ``n_used`` (galaxies with
        no flagged measurement).
    """
    if measure is None:
        from .measurement.api import measure_arrays as measure
    G = len(noiseless)
    if len(noise_fields) != G or (noise_fields_opposite is not None and len(noise_fields_opposite) != G):
        raise InputError("cosmos_noise_shear_test: noiseless and noise fields must list the same galaxies")
    if isinstance(psf_images, np.ndarray) and psf_images.ndim == 2:
        psf_images = [psf_images] * G
    e0_all, de_all = [], []
    for g in range(G):
        base = np.asarray(noiseless[g], dtype=np.float64)
        plus = np.asarray(noise_fields[g], dtype=np.float64)
        if base.ndim != 3 or base.shape[0] != 2 or plus.ndim != 4 or plus.shape[1:] != base.shape:
            raise InputError(f"cosmos_noise_shear_test: galaxy {g}: noiseless {base.shape} must be (2, M, M) and "
                             f"noise fields {plus.shape} (K, 2, M, M)")
        m0 = measure(base, psf_images[g])
        e0 = np.stack([m0["e1_corr"], m0["e2_corr"]])              # (2 comp, 2 rot)
        flags = [m0["flag"] != 0]

        def shift(fields):
            # mean over realisations of e(base + f) - e(base), or with the antithetic
            # field -f the average of both, which cancels the first-order term
            signs = (1.0, -1.0) if antithetic else (1.0,)
            total = 0.0
            for sign in signs:
                m = measure(base[None] + sign * fields, psf_images[g])
                # the paper's e_tot < 2 cut applies to every measured image
                flags.append((m["flag"] != 0) | ~(np.hypot(m["e1_corr"], m["e2_corr"]) < e_max))
                total = total + np.stack([m["e1_corr"], m["e2_corr"]])   # (2 comp, K, 2 rot)
            return total / len(signs) - e0[:, None, :]

        de = shift(plus)
        if noise_fields_opposite is not None:
            de = 0.5 * (de - shift(np.asarray(noise_fields_opposite[g], dtype=np.float64)))
        if any(np.any(f) for f in flags):
            continue
        if not (np.all(m0["R2"] > r2_min) and np.all(np.hypot(m0["e1_corr"], m0["e2_corr"]) < e_max)):
            continue
        e0_all.append(e0)
        de_all.append(de.mean(axis=(1, 2)))                       # (2 comp,)
    n_used = len(de_all)
    result = {"n_galaxies": G, "n_used": n_used, "gamma_input": float(gamma_input)}
    if n_used < 2:
        from .errors import TooFewGalaxies

        raise TooFewGalaxies(f"cosmos_noise_shear_test: only {n_used} of {G} galaxies measured without flags "
                             "(it needs 2)")
    e0 = np.stack(e0_all)                                          # (G', 2, 2)
    e_rms2 = 0.5 * np.mean(np.sum(e0 ** 2, axis=1))
    per_gal = np.stack(de_all) / (2.0 * (1.0 - e_rms2)) / gamma_input  # (G', 2)
    boot = np.random.default_rng(np.random.SeedSequence((int(seed), 85))).integers(0, n_used, (n_boot, n_used))
    est, err = per_gal.mean(axis=0), per_gal[boot].mean(axis=1).std(axis=0)
    result["e_rms"] = float(np.sqrt(e_rms2))
    for a in (0, 1):
        result[f"dgamma{a + 1}_over_gamma"] = float(est[a])
        result[f"dgamma{a + 1}_over_gamma_err"] = float(err[a])
    return result


def cosmos_noise_shear_validation(catalog=None, target=None, *, gamma_input: float = 0.1,
                                  realizations: int = 4, seed: int = 0, mag_max: float | None = None,
                                  whiten_factor: float = 1.001, measure=None, r2_min: float = 1.0 / 3.0,
                                  e_max: float = 2.0, padding: str = "noise") -> dict:
    """Run the section 8.5 test on a catalogue: unwhitened and whitened sheared COSMOS noise.

    For each galaxy: the shear-free images at rotations 0/90; ``realizations``
    pure-noise stamps of the galaxy's stamp shape drawn from the COSMOS
    correlation function scaled to its NOISE_VARIANCE (the paper's "galaxy
    masked out" stamp), run through the same kernel with shears
    ``(+gamma_input, 0)`` and ``(-gamma_input, 0)`` (no flux
    renormalisation is applied to either, so the galaxy/noise ratio is the
    COSMOS one); and the same fields whitened to ``whiten_factor`` times the
    largest propagated spectral density of that galaxy (same whitening seeds
    for both signs).  The antisymmetric estimator of
    :func:`cosmos_noise_shear_test` is used.

    Parameters
    ----------
    catalog : Catalog or str, optional
        Default: ``open_catalog("cosmos26")`` (100 real COSMOS galaxies, F814W
        20.2-26).  Galaxies without a finite NOISE_VARIANCE are skipped.
    target : TargetPSF, optional
        Default: Kolmogorov PSF of FWHM 1.4" on 0.396" pixels (SDSS-like).
    mag_max : float, optional
        Keep galaxies brighter than this (the paper's sample: F814W < 22.5).
    padding : {"noise", "zero"}
        ``"noise"``: the noise stamp covers the preimage of the output stamp
        and the kernel's reach (as with noise padding of the input), so the
        output noise is stationary and whitening makes it white.  ``"zero"``: the noise stamp has the
        galaxy stamp's own shape (the paper's test; the sheared noise then
        covers only the stamp's footprint and whitening, which acts on the
        power spectrum, cannot remove its non-stationary part).

    Returns
    -------
    dict
        ``unwhitened`` and ``whitened``: the dicts of
        :func:`cosmos_noise_shear_test`; ``gamma_input``; ``idents`` used.
    """
    from . import kernel, stamps
    from .catalog import open_catalog
    from .psf import KolmogorovPSF

    if padding not in _PADDING:
        raise InputError(f"cosmos_noise_shear_validation: padding must be one of {_PADDING}, got {padding!r}")
    cat = open_catalog("cosmos26" if catalog is None else catalog) if not hasattr(catalog, "galaxy") else catalog
    target = KolmogorovPSF(fwhm=1.4, scale=0.396) if target is None else target
    jac0 = kernel.jacobians([(0.0, 0.0)], [0.0, 90.0])
    jac = kernel.jacobians([(gamma_input, 0.0), (-gamma_input, 0.0)], [0.0, 90.0])
    noiseless, psfs, plus, minus, wplus, wminus, idents, skipped = [], [], [], [], [], [], [], []
    for i in range(len(cat)):
        g = cat.galaxy(i)
        if mag_max is not None and not (g.mag < mag_max):
            continue
        if not (np.isfinite(g.noise_variance) and g.noise_variance > 0):
            skipped.append(int(g.ident))   # no COSMOS noise level to scale the correlation to
            continue
        img = stamps.validate_image(g.image, f"galaxy {g.ident}")
        psf, _ = stamps.normalised_psf(g.psf, f"PSF of galaxy {g.ident}")
        size = stamps.stamp_size(stamps.half_light_radius(img), target.fwhm, g.pixel_scale, target.scale)
        res = kernel.reconvolve(img, psf, target, jac0, pixel_scale=g.pixel_scale, size=size)
        xi = cosmos_correlation(float(g.noise_variance))
        shape = img.shape
        if padding == "noise":
            # the preimage of the output stamp (shear <= 0.2 at rotations 0/90) plus the kernel's reach
            side = int(math.ceil(1.3 * size * target.scale / g.pixel_scale + 4 * target.fwhm / g.pixel_scale))
            shape = (max(shape[0], side), max(shape[1], side))
        # whitening level from the stationary output power on the stamp's grid
        T, qx, qy, _ = kernel.transfer_function(psf, target, jac, pixel_scale=g.pixel_scale, size=size)
        power = propagated_noise_power(xi, T, qx, qy)                   # (2 sign, 2 rot, M, M//2+1)
        level = whiten_factor * float(noise_summary(power)["noise_power_max"].max())
        # the noise stamps through the kernel as reconvolve does it (internal grid, cut to the stamp)
        grid = kernel.internal_grid_size(shape, jac, pixel_scale=g.pixel_scale, target=target, size=size)
        TG, qxG, qyG, _ = kernel.transfer_function(psf, target, jac, pixel_scale=g.pixel_scale, size=grid)
        stamps_k = np.stack([correlated_noise(shape, xi, rng_for(seed, int(g.ident), NOISE_STAMP_STREAM, k))
                             for k in range(realizations)])
        fields = noise_field_through_transfer(stamps_k, TG, qxG, qyG, size=size)   # (K, 2, 2, M, M)
        white = np.empty_like(fields)
        for k in range(realizations):
            for r in range(2):
                for sgn in range(2):
                    # the same whitening draw for both signs of the shear
                    white[k, sgn, r] = fields[k, sgn, r] + whitening_noise(
                        power[sgn, r], level, rng_for(seed, int(g.ident), NOISE_STAMP_STREAM + 1 + r, k))
        noiseless.append(res.images[0])
        psfs.append(target.image(size))
        plus.append(fields[:, 0]); minus.append(fields[:, 1])
        wplus.append(white[:, 0]); wminus.append(white[:, 1])
        idents.append(int(g.ident))
    if not idents:
        raise InputError("cosmos_noise_shear_validation: no galaxy passes the magnitude cut")
    kw = dict(gamma_input=gamma_input, measure=measure, seed=seed, r2_min=r2_min, e_max=e_max)
    return {
        "gamma_input": float(gamma_input),
        "idents": idents,
        "skipped_no_noise_variance": skipped,
        "unwhitened": cosmos_noise_shear_test(noiseless, plus, psfs, noise_fields_opposite=minus, **kw),
        "whitened": cosmos_noise_shear_test(noiseless, wplus, psfs, noise_fields_opposite=wminus, **kw),
    }
