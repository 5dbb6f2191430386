"""The run configuration's ``noise:`` section and the matching ``shera-dask simulate`` flags.

:class:`NoiseConfig` holds and checks the section (every bad value is a
:class:`~shera_dask.errors.ConfigError` naming its key); :func:`split_noise` separates the
per-galaxy noise levels (distributions, catalogue columns) from it; :func:`add_noise_arguments`
and :func:`noise_config_from_args` are the command-line form of the same section.  The noise
models' names (:data:`~shera_dask.noise.kinds.NOISE_KINDS`, ...) and their random draws are the
:mod:`shera_dask.noise` package's.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from ..errors import UNSET, ConfigError
from ..noise.kinds import (
    CORRELATION_KINDS,
    NOISE_KINDS,
    NOISE_LEVEL_KEYS,
    PADDING_KINDS,
    SHORTFALL_ACTIONS,
)
from .distributions import distribution_from_config

__all__ = ["NoiseConfig", "split_noise", "add_noise_arguments", "noise_config_from_args"]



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
        if self.on_shortfall not in SHORTFALL_ACTIONS:
            bad("on_shortfall", f"must be one of {', '.join(SHORTFALL_ACTIONS)}")
        if self.padding not in PADDING_KINDS:
            bad("padding", f"must be one of {', '.join(PADDING_KINDS)}")
        if self.correlation not in CORRELATION_KINDS:
            bad("correlation", f"must be one of {', '.join(CORRELATION_KINDS)}")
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


def _noise_error(key: str, message: str, value=UNSET) -> ConfigError:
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
    g.add_argument("--on-shortfall", choices=SHORTFALL_ACTIONS, default=d.on_shortfall,
                   help="when whitening or symmetrizing is impossible: raise or flag the galaxy")
    g.add_argument("--padding", choices=PADDING_KINDS, default=d.padding,
                   help="pad input stamps with zeros or with correlated noise")
    g.add_argument("--noise-correlation", choices=CORRELATION_KINDS, default=d.correlation,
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


def split_noise(noise: dict | None) -> tuple[dict | None, dict]:
    """Separate the per-galaxy noise levels from the rest of a ``noise:`` section.

    Returns
    -------
    base : dict or None
        The section with each per-galaxy level replaced by a representative
        number (what :class:`NoiseConfig` validates).
    levels : dict
        ``{"variance" | "sky": Distribution}`` of the levels that are not plain numbers.
    """
    if not isinstance(noise, dict):
        return noise, {}
    base, levels = dict(noise), {}
    for key in NOISE_LEVEL_KEYS:
        value = base.get(key)
        # a column is named by an identifier; any other string is left to NoiseConfig's number check
        if isinstance(value, dict) or (isinstance(value, str) and value.isidentifier()):
            dist = distribution_from_config(f"noise.{key}", value, columns=True)
            levels[key] = dist
            typical = dist.typical
            base[key] = typical if math.isfinite(typical) and typical > 0 else 1.0
    return base, levels
