"""The estimator on per-galaxy sums: the point estimate, bootstrap resamples and bins alike.

A fit reduces its images to per-galaxy partial sums (:class:`GalaxySums`, :func:`galaxy_sums`);
:func:`evaluate_sums` turns them, for each row of galaxy multiplicities, into e_rms, the
responsivity (metacal: ``<R>``), the ensemble shear of every shear set, m, c and the leakage
alpha under a :class:`FitModel`.  :func:`bootstrap` resamples the galaxies; :func:`spread` is
the error over the valid resamples.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ..errors import InputError
from .ensemble import erms_terms, linear_fit, pair_terms, responsivity
from .leakage import leakage_fit, leakage_terms
from .metacal import inverse_2x2, metacal_shear, response_terms
from .weighting import FitInputs


def _pair_factor(kind: str, e_rms):
    """``S`` of ``gamma_hat = sum w sum_r e / (2 R S sum w)``: the responsivity for distortions; 1/2
    for shear estimates, whose weighted mean over each rotation pair estimates g directly."""
    if kind == "shear":
        return np.full(np.shape(e_rms), 0.5)
    if kind != "distortion":
        raise InputError(f"no pair factor for estimate kind {kind!r} (metacal has its response R)")
    return responsivity(e_rms)


@dataclasses.dataclass
class GalaxySums:
    """Per-galaxy partial sums of one estimator: everything it needs, summed over shear sets' images.

    ``num_g (G, S, 2)``, ``den_g (G, S)``: the pair estimator (:func:`pair_terms`);
    ``num_e, den_e (G,)``: e_rms^2 (:func:`erms_terms`); ``leak``: the leakage
    fit's (X, XX, XY), each (G, S, 2) (metacal: XY (G, S, 2, 2), every component
    of the estimate against every component of the PSF distortion), or None;
    ``num_r (G, S, 2, 2)``: metacal's pair response sums (:func:`response_terms`), or None.
    """

    num_g: np.ndarray
    den_g: np.ndarray
    num_e: np.ndarray
    den_e: np.ndarray
    leak: tuple | None = None
    num_r: np.ndarray | None = None

    def take(self, idx) -> "GalaxySums":
        return GalaxySums(self.num_g[idx], self.den_g[idx], self.num_e[idx], self.den_e[idx],
                     None if self.leak is None else tuple(t[idx] for t in self.leak),
                     None if self.num_r is None else self.num_r[idx])


def galaxy_sums(inp: FitInputs, mask=None, e=None, r=None, x=None, response=None) -> GalaxySums:
    """The per-galaxy sums of ``inp`` (optionally with another mask, estimates ``e = (e1, e2)``,
    e_rms estimates ``r``, metacal responses ``response``), with the leakage terms of the shifted
    PSF distortions ``x`` (G, 2)."""
    mask = inp.mask if mask is None else mask
    e1, e2 = (inp.e1, inp.e2) if e is None else e
    r1, r2 = (inp.r1, inp.r2) if r is None else r
    response = inp.response if response is None else response
    sig_sub = inp.sig_sub if e is None else None
    num_g, den_g = pair_terms(e1, e2, inp.weights, mask)
    num_e, den_e = erms_terms(r1, r2, inp.weights, mask, sig_sub)
    leak = None if x is None else leakage_terms(num_g, den_g, x, full=inp.kind == "metacal")
    num_r = response_terms(response, inp.weights, mask) if inp.kind == "metacal" else None
    return GalaxySums(num_g, den_g, num_e, den_e, leak, num_r)


@dataclasses.dataclass(frozen=True)
class FitModel:
    """What turns sums into m, c: the estimate's kind, shears, rotations, the fit's terms."""

    kind: str
    g: np.ndarray               # (S, 2)
    n_rotations: int
    quadratic: bool = False
    varies: np.ndarray | None = None   # (2,) bool: leakage components fitted (None: no leakage)
    x0: np.ndarray | None = None       # (2,) shift of the PSF distortions


def evaluate_sums(sums: GalaxySums, counts, model: FitModel, s=None) -> dict:
    """The estimator for each row of galaxy multiplicities ``counts`` (B, G).

    Parameters
    ----------
    sums : GalaxySums
    counts : ndarray (B, G)
        Galaxy multiplicities (ones: the point estimate; multinomial: bootstrap
        resamples; zeros outside a bin: that bin).
    model : FitModel
    s : ndarray (B,), optional
        Pair factor (responsivity) to use instead of the one from the sums' e_rms;
        metacal: the response ``<R>`` (B, S, 2, 2) to use instead of the sums' own.

    Returns
    -------
    dict of arrays over B
        ``e_rms2 (B,)``, ``s (B,)`` (metacal: ``<R>`` (B, S, 2, 2)), ``responsivity
        (B,)`` (``S_sh``; 1 for shears; metacal: ``(R11 + R22) / 2`` of ``<R>``
        averaged over the shear sets), ``gamma_hat (B, S, 2)``, ``coef (B, 2, P)``
        (m, c[, q] per component), ``alpha (B, 2)`` (NaN where not fitted),
        ``valid (B,)``: the resample constrains the fit (every shear set has
        weight, a non-negative e_rms^2 for distortions, a response of positive
        determinant for metacal, finite coefficients).
    """
    counts = np.asarray(counts, float)
    metacal = model.kind == "metacal"
    with np.errstate(all="ignore"):
        e2ms = 0.5 * (counts @ sums.num_e) / (counts @ sums.den_e)
        num = np.einsum("bg,gsc->bsc", counts, sums.num_g)
        den = counts @ sums.den_g
        scale = 2.0 * model.n_rotations
        if metacal:   # g_hat = <R>^-1 <e> per shear set
            num_r = np.einsum("bg,gsij->bsij", counts, sums.num_r)
            gh, s = metacal_shear(num, num_r, den, model.n_rotations, None if s is None else np.asarray(s, float))
            resp = 0.5 * (s[..., 0, 0] + s[..., 1, 1]).mean(axis=1)
            r_inv = inverse_2x2(s)
        else:
            if s is None:
                s = _pair_factor(model.kind, np.sqrt(np.clip(e2ms, 0.0, None)))
            s = np.asarray(s, float)
            gh = num / (scale * s[:, None, None] * den[:, :, None])
            resp = s if model.kind == "distortion" else np.ones_like(s)
        alpha = np.full((len(counts), 2), np.nan)
        inter = gh
        spread_ok = True
        if model.varies is not None:
            lt = [np.einsum("bg,gs...->bs...", counts, t) for t in sums.leak]
            if metacal:   # the regression of the calibrated estimates <R>^-1 num (pair factor 1/2)
                y = np.einsum("bsij,bsj->bsi", r_inv, num)
                lt[2] = np.einsum("bsij,bsij->bsi", r_inv, lt[2])
                a_b, xbar = leakage_fit(den, y, *lt, np.full(len(counts), 0.5 * scale))
            else:
                a_b, xbar = leakage_fit(den, num, *lt, scale * s)
            a_b = np.where(model.varies, a_b, 0.0)
            # a resample whose PSF distortions do not vary within the shear sets (one galaxy drawn
            # again and again) leaves alpha to rounding errors: it does not constrain the fit
            sxx = np.sum(lt[1] - lt[0] ** 2 / den[..., None], axis=1)
            spread_ok = (sxx > 1e-9 * np.sum(lt[1], axis=1))[:, model.varies].all(axis=1)
            inter = gh - a_b[:, None, :] * (xbar + model.x0)
            alpha = np.where(model.varies, a_b, np.nan)
        coef = np.stack([linear_fit(model.g[:, a], inter[..., a], quadratic=model.quadratic) for a in (0, 1)], 1)
    valid = np.isfinite(coef).all(axis=(1, 2)) & (den > 0).all(axis=1)
    if metacal:
        with np.errstate(invalid="ignore"):
            valid &= np.isfinite(s).all(axis=(1, 2, 3)) & \
                (s[..., 0, 0] * s[..., 1, 1] - s[..., 0, 1] * s[..., 1, 0] > 0).all(axis=1)
    else:
        valid &= np.isfinite(s)
    if model.kind == "distortion":
        valid &= e2ms >= 0
    if model.varies is not None:
        valid &= np.isfinite(alpha[:, model.varies]).all(axis=1) & spread_ok
    return {"e_rms2": e2ms, "s": s, "responsivity": resp, "gamma_hat": gh, "coef": coef, "alpha": alpha,
            "valid": valid}


def bootstrap(evaluate, n_gal: int, n_bootstrap: int, seed: int) -> dict:
    """Resample the galaxies with replacement ``n_bootstrap`` times and collect ``evaluate(counts)``.

    ``evaluate`` maps counts (B, G) to ``{name: (values (B, ...), valid (B,))}``;
    the same resamples serve every name (paired bootstrap).  Returns
    ``{name: (values (n_bootstrap, ...), valid (n_bootstrap,))}``.
    """
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 5]))
    out: dict = {}
    block = max(1, int(2_000_000 // max(1, n_gal)))
    for start in range(0, n_bootstrap, block):
        nb = min(block, n_bootstrap - start)
        counts = rng.multinomial(n_gal, np.full(n_gal, 1.0 / n_gal), size=nb).astype(float)
        for name, (values, valid) in evaluate(counts).items():
            out.setdefault(name, ([], []))
            out[name][0].append(values)
            out[name][1].append(valid)
    return {k: (np.concatenate(v), np.concatenate(ok)) for k, (v, ok) in out.items()}


def spread(values, valid):
    """Standard deviation (ddof 1) over the valid resamples, NaN with fewer than 2."""
    v = np.asarray(values)[np.asarray(valid, bool)]
    if len(v) < 2:
        return np.full(np.shape(values)[1:], np.nan)
    with np.errstate(all="ignore"):
        return v.std(axis=0, ddof=1)
