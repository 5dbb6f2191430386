"""Figures of a run (matplotlib extra: ``pip install shera-dask[plot]``).

Every function takes already-computed numbers (arrays, or the Datasets of
:mod:`shera_dask.calibration`), draws one figure with the Agg backend, writes it
to ``path`` when given and returns the :class:`matplotlib.figure.Figure`.
:func:`plot_run` draws all of them from a run's measurement Dataset.

* :func:`plot_stamps` - the paper's Fig. 4: COSMOS stamp, simulated ground
  image, sheared image and the difference;
* :func:`plot_shear_fit` - Fig. 7: input vs estimated shears and the m/c fits;
* :func:`plot_trends` - Fig. 6: shear bias against R2, |e| and Sersic n;
* :func:`plot_erms_magnitude` - Fig. 8: e_rms against magnitude;
* :func:`plot_psf_leakage` - the additive bias against the per-galaxy target-PSF
  distortion and the leakage fit (runs with per-galaxy PSFs only);
* validation figures (:mod:`shera_dask.validation`): :func:`plot_fourier_accuracy`,
  :func:`plot_rotation_test`, :func:`plot_orig_vs_rot` (Fig. 5),
  :func:`plot_pd_comparison` (Fig. 9).
"""

from __future__ import annotations

import json
import math
import pathlib
import warnings

import numpy as np

from . import calibration as cal
from .catalog import open_catalog
from .config import RunConfig
from .errors import SheraError
from .simulation import simulate


def _pyplot():
    try:
        import matplotlib
    except ImportError as exc:  # pragma: no cover - the extra is installed in the test env
        raise SheraError("plots need matplotlib: pip install 'shera-dask[plot]'") from exc
    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _finish(fig, path):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # tight_layout on crowded twin axes
        fig.tight_layout()
    if path is not None:
        path = pathlib.Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=110)
        # written: pyplot need not keep it (the returned Figure stays usable); a run's or the
        # validation's many figures would otherwise pile up in pyplot ("more than 20 figures")
        _pyplot().close(fig)
    return fig


def _extent(shape, scale):
    """Axis extent in arcsec, centred on pixel N//2."""
    ny, nx = shape
    cy, cx = ny // 2, nx // 2
    return [(-cx - 0.5) * scale, (nx - cx - 0.5) * scale, (-cy - 0.5) * scale, (ny - cy - 0.5) * scale]


def plot_stamps(cosmos, ground, sheared, *, cosmos_scale=0.03, ground_scale=0.396, shear=(0.0, 0.0),
                reference_shear=(0.0, 0.0), title=None, path=None, input_label="COSMOS (HST)"):
    """The paper's Fig. 4: COSMOS stamp, simulated ground image, sheared image, difference.

    Parameters
    ----------
    cosmos : ndarray (ny, nx) or None
        The HST stamp (panel left out when None).
    ground, sheared : ndarray (n, n)
        Simulated target images at ``reference_shear`` and ``shear``.
    cosmos_scale, ground_scale : float
        Pixel scales, arcsec/pixel (axes in arcsec).
    input_label : str
        Title of the input-stamp panel (the survey it came from).
    """
    plt = _pyplot()

    def shear_words(g):
        return "unsheared" if g[0] == 0 and g[1] == 0 else f"g=({g[0]:+.3f}, {g[1]:+.3f})"

    panels = ([(input_label, cosmos, cosmos_scale)] if cosmos is not None else []) + [
        (f"simulated, {shear_words(reference_shear)}", ground, ground_scale),
        (f"simulated, {shear_words(shear)}", sheared, ground_scale),
    ]
    fig, axes = plt.subplots(1, len(panels) + 1, figsize=(3.3 * (len(panels) + 1), 3.4))
    for ax, (name, img, scale) in zip(axes, panels):
        img = np.asarray(img, float)
        vmax = np.max(img)
        im = ax.imshow(img, origin="lower", cmap="gray_r", extent=_extent(img.shape, scale),
                       vmin=-0.05 * vmax, vmax=vmax)
        ax.set_title(name, fontsize=9)
        ax.set_xlabel("arcsec")
        fig.colorbar(im, ax=ax, fraction=0.046, pad=0.03)
    diff = np.asarray(sheared, float) - np.asarray(ground, float)
    lim = np.max(np.abs(diff)) or 1.0
    im = axes[-1].imshow(diff, origin="lower", cmap="RdBu_r", vmin=-lim, vmax=lim,
                         extent=_extent(diff.shape, ground_scale))
    axes[-1].set_title("difference (shear effect)" if reference_shear == (0.0, 0.0) else "difference", fontsize=9)
    axes[-1].set_xlabel("arcsec")
    fig.colorbar(im, ax=axes[-1], fraction=0.046, pad=0.03)
    if title:
        fig.suptitle(title, fontsize=10)
    return _finish(fig, path)


def plot_shear_fit(result, path=None):
    """The paper's Fig. 7: input and estimated shears, and ``gamma_hat - gamma`` against gamma with the fit.

    With PSF leakage fitted (per-galaxy PSFs) the estimates shown are the fit's intercepts,
    ``gamma_hat - alpha <e_PSF>`` per shear set, to which the line ``m gamma + c`` is fitted.

    Parameters
    ----------
    result : xarray.Dataset
        Output of :func:`shera_dask.calibration.fit_shear_bias`.
    """
    plt = _pyplot()
    g = np.asarray(result["gamma"].values)
    gh = np.asarray(result["gamma_hat"].values)
    err = np.asarray(result["gamma_hat_err"].values)
    if "psf_e_mean" in result:
        # with PSF leakage the m, c fit is to gamma_hat - alpha <e_PSF> of each shear set: show that
        alpha = np.array([float(result["alpha1"]), float(result["alpha2"])])
        gh = gh - np.nan_to_num(alpha * np.asarray(result["psf_e_mean"].values))
    fig, axes = plt.subplots(3, 1, figsize=(5.0, 10.5))
    ax = axes[0]
    ax.plot(g[:, 0], g[:, 1], "o", mfc="none", color="k", label="input")
    ax.plot(gh[:, 0], gh[:, 1], "x", color="C3", label="estimated")
    ax.set_xlabel(r"$\gamma_1$")
    ax.set_ylabel(r"$\gamma_2$")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(fontsize=8)
    kind = "noisy" if int(result.attrs.get("noisy", 0)) else "noiseless"
    ax.set_title(f"{kind}: {int(result['n_galaxies'])} galaxies", fontsize=9)
    for a, ax in ((0, axes[1]), (1, axes[2])):
        k = a + 1
        m, c = float(result[f"m{k}"]), float(result[f"c{k}"])
        ax.errorbar(g[:, a], gh[:, a] - g[:, a], yerr=err[:, a], fmt="o", color="k", ms=4)
        xs = np.linspace(g[:, a].min(), g[:, a].max(), 50)
        fit = m * xs + c + (float(result[f"q{k}"]) * xs ** 2 if f"q{k}" in result else 0.0)
        ax.plot(xs, fit, "-", color="C0",
                label=f"m{k} = {m:+.4f} ± {float(result[f'm{k}_err']):.4f}\n"
                      f"c{k} = {c:+.2e} ± {float(result[f'c{k}_err']):.1e}")
        ax.axhline(0, color="0.6", lw=0.8)
        ax.set_xlabel(rf"$\gamma_{k}$")
        ax.set_ylabel(rf"$\hat\gamma_{k} - \gamma_{k}$"
                      + (r"  $- \alpha \langle e^\mathrm{PSF}\rangle$" if "psf_e_mean" in result else ""))
        ax.legend(fontsize=8)
    return _finish(fig, path)


_TREND_LABELS = {"R2": r"$R_2$", "e": r"$|e|$ (intrinsic)", "sersic_n": r"Sérsic $n$"}


def plot_trends(trends, path=None):
    """The paper's Fig. 6: per-galaxy multiplicative bias in bins of R2, |e| and Sersic n.

    Parameters
    ----------
    trends : dict
        Output of :func:`shera_dask.calibration.shear_bias_trends`.  The Sérsic n panel is
        drawn when some selected galaxy has an ``sersic_n`` (a run whose galaxies the
        catalogue's parametric fits do not cover has one of NaN only).
    """
    plt = _pyplot()
    names = [n for n in ("R2", "e") if n in trends]
    if "sersic_n" in trends and trends["sersic_n"]["count"].values.sum() > 0:
        names.append("sersic_n")
    fig, axes = plt.subplots(len(names), 1, figsize=(5.0, 3.4 * len(names)), squeeze=False)
    table = trends["galaxies"]
    sel = np.asarray(table["selected"].values)
    for ax, name in zip(axes[:, 0], names):
        t = trends[name]
        x = np.asarray(t[f"{name}_bin"].values)
        good = np.asarray(t["count"].values) > 0
        ax.errorbar(x[good], t["median"].values[good], yerr=t["median_err"].values[good], fmt="o-",
                    color="k", ms=4, label="median")
        # the mean is a statistic of each bin: one box per bin over its range, not a band joining bins
        edges = np.asarray(t[f"{name}_edges"].values)
        mean, err = t["mean"].values, t["mean_err"].values
        for k in np.flatnonzero(good):
            lo, hi = edges[k], edges[k + 1]
            ax.fill_between([lo, hi], mean[k] - err[k], mean[k] + err[k], color="C0", alpha=0.25, lw=0,
                            label="mean ± 1σ (per bin)" if k == np.flatnonzero(good)[0] else None)
            ax.plot([lo, hi], [mean[k], mean[k]], "-", color="C0", lw=1.0)
        ax.axhline(0, color="0.6", lw=0.8)
        ax.set_xlabel(_TREND_LABELS[name])
        ax.set_ylabel(r"$(\hat\gamma - \gamma)/\gamma$  (per-galaxy $m$)")
        # above the axes: a legend inside would hide data points
        ax.legend(fontsize=8, loc="lower left", bbox_to_anchor=(0.0, 1.0), ncol=2, frameon=False,
                  borderaxespad=0.2)
        hist = ax.twinx()
        vals = np.asarray(table[name].values)[sel]
        hist.hist(vals[np.isfinite(vals)], bins=np.asarray(t[f"{name}_edges"].values), color="0.85",
                  zorder=0)
        hist.set_ylabel("galaxies", color="0.5")
        ax.set_zorder(hist.get_zorder() + 1)
        ax.patch.set_visible(False)
    return _finish(fig, path)


def plot_psf_leakage(leakage, result, path=None):
    """Additive shear bias against the target-PSF distortion, with the leakage fit ``c + alpha e_PSF``.

    Parameters
    ----------
    leakage : dict
        Output of :func:`shera_dask.calibration.additive_bias_vs_psf`.
    result : xarray.Dataset
        The :func:`shera_dask.calibration.fit_shear_bias` it was computed from.
    """
    plt = _pyplot()
    names = [n for n in ("psf_e1", "psf_e2") if n in leakage]
    fig, axes = plt.subplots(len(names), 1, figsize=(5.0, 3.4 * len(names)), squeeze=False)
    table = leakage["galaxies"]
    kind = "noisy" if int(result.attrs.get("noisy", 0)) else "noiseless"
    for ax, name in zip(axes[:, 0], names):
        k = name[-1]
        t = leakage[name]
        x = np.asarray(t[f"{name}_bin"].values)
        good = np.asarray(t["count"].values) > 1
        ax.errorbar(x[good], t["mean"].values[good], yerr=t["mean_err"].values[good], fmt="o", color="k",
                    ms=4, label="binned galaxies (mean ± 1σ)")
        edges = np.asarray(t[f"{name}_edges"].values)
        xs = np.linspace(edges[0], edges[-1], 50)
        c, a = float(result[f"c{k}"]), float(result[f"alpha{k}"])
        ax.plot(xs, c + a * xs, "-", color="C0",
                label=rf"$c_{k} + \alpha_{k} e^\mathrm{{PSF}}_{k}$: $\alpha_{k}$ = {a:+.4f} ± "
                      f"{float(result[f'alpha{k}_err']):.4f}\n"
                      f"c{k} = {c:+.2e} ± {float(result[f'c{k}_err']):.1e}")
        ax.axhline(0, color="0.6", lw=0.8)
        ax.set_xlabel(rf"target-PSF distortion $e^\mathrm{{PSF}}_{k}$")
        ax.set_ylabel(rf"$\hat e_{k} - (1 + m_{k})\,g_{k}$  (per galaxy)")
        ax.set_title(f"PSF leakage ({kind}): {int(result['n_galaxies'])} galaxies", fontsize=9)
        ax.legend(fontsize=8, loc="best")
        hist = ax.twinx()
        vals = np.asarray(table[name].values)
        hist.hist(vals[np.isfinite(vals)], bins=edges, color="0.85", zorder=0)
        hist.set_ylabel("galaxies", color="0.5")
        ax.set_zorder(hist.get_zorder() + 1)
        ax.patch.set_visible(False)
    return _finish(fig, path)


def plot_erms_magnitude(erms, path=None):
    """The paper's Fig. 8: e_rms per component against magnitude, noiseless and noisy.

    Parameters
    ----------
    erms : xarray.Dataset
        Output of :func:`shera_dask.calibration.erms_vs_magnitude`.
    """
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6.0, 4.0))
    x = np.asarray(erms["mag_bin"].values)
    styles = {"e_rms_noiseless": ("--", "noiseless"),
              "e_rms_noisy_raw": ((0, (8, 3)), "noisy, before noise subtraction"),
              "e_rms_noisy": ("-", "noisy, 2 sigma_e^2 subtracted")}
    for name, (ls, label) in styles.items():
        if name in erms:
            ax.plot(x, erms[name].values, linestyle=ls, marker="o", ms=4, label=label)
    ax.set_xlabel("magnitude")
    ax.set_ylabel(r"$e_\mathrm{rms}$ per component")
    ax.legend(fontsize=8)
    for xi, n in zip(x, erms["count"].values):
        ax.annotate(str(int(n)), (xi, 0.02), xycoords=("data", "axes fraction"), ha="center", fontsize=7,
                    color="0.4")
    return _finish(fig, path)


def _input_galaxy(ds, gi):
    """The catalogue galaxy of the run's galaxy number ``gi`` and its survey label ((None, None) when not found).

    Uses the store's ``catalog_index`` coordinate when present (IDENTs can repeat
    across the bundled samples), else the first catalogue row with the IDENT.
    """
    try:
        source = json.loads(ds.attrs["config"]).get("catalog", "bundled")
        cat = open_catalog(source)
        if "catalog_index" in ds.variables:
            row = int(ds["catalog_index"].values[gi]) % len(cat)
        else:
            row = int(np.flatnonzero(np.asarray(cat.ids) == int(ds["galaxy"].values[gi]))[0])
        gal = cat.galaxy(row)
        return gal, _survey_label(str(cat.table["source"][row]))
    except Exception:  # noqa: BLE001 - the figure is drawn without the input panel
        return None, None


def _survey_label(source: str) -> str:
    """Title of the input-stamp panel from the catalogue's ``source`` (bundled piece or file stem)."""
    low = source.lower()
    if "aegis" in low:
        return "AEGIS (HST F814W)"
    if any(k in low for k in ("cosmos", "test100533", "shera")):
        return "COSMOS (HST F814W)"
    return f"input stamp ({source})"


def _unsheared_and_sheared(ds, gi, gal, shear):
    """Noiseless images of galaxy ``gi`` at g = 0 and at ``shear`` (rotation 0), scaled to its counts.

    A run whose shears include (0, 0) has the unsheared image in the store; otherwise both
    are simulated here from the input stamp with the run's target PSF and stamp size (None
    when that is not possible, e.g. without the catalogue).
    """
    if gal is None:
        return None
    try:
        config = RunConfig.from_dict(json.loads(ds.attrs["config"]), check=False)
        target = config.target_psf()
        size = int(ds.sizes["y"])
        counts = float(ds["counts"].values[gi]) if "counts" in ds.variables else None
        images = simulate(gal.image, gal.psf, target, pixel_scale=gal.pixel_scale, target_scale=target.scale,
                          shears=[(0.0, 0.0), shear], rotations=[0.0], size=size, band_limit="ignore",
                          flux=counts if counts and np.isfinite(counts) else None)[:, 0]
    except Exception:  # noqa: BLE001 - the figure falls back to the store's two shears
        return None
    return images[0], images[1]


def plot_run(ds, out_dir, *, noisy=None, n_bootstrap=200, galaxy=None, skipped=None):
    """All figures of a run into ``out_dir``; returns the list of PNG paths.

    Parameters
    ----------
    ds : xarray.Dataset
        Measurement Dataset (store layout); images are read only for the one
        galaxy of the stamp figure.
    noisy : bool, optional
        Fit the noisy measurements (default: when the Dataset has them).
    galaxy : int, optional
        IDENT of the galaxy of the stamp figure (default: the first unflagged one).
    skipped : list, optional
        Receives ``(file name, reason)`` for each figure that is not drawn.

    Raises
    ------
    SheraError
        ``galaxy`` is not in the run (before anything is drawn or created).
    """
    if galaxy is not None:
        _galaxy_index(ds, galaxy)
    skipped = [] if skipped is None else skipped
    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    fits = {}
    kinds = [False] + ([True] if ("e1_corr_noisy" in ds.variables and ds.sizes.get("realization", 0)
                                  and noisy is not False) else [])
    for kind in kinds:
        try:
            fits[kind] = cal.fit_shear_bias(ds, noisy=kind, n_bootstrap=n_bootstrap)
        except SheraError as exc:
            skipped.append((f"shear_fit_{'noisy' if kind else 'noiseless'}.png", " ".join(str(exc).split())))
            continue
        p = out / f"shear_fit_{'noisy' if kind else 'noiseless'}.png"
        plot_shear_fit(fits[kind], p)
        paths.append(p)
        if np.isfinite([float(fits[kind]["alpha1"]), float(fits[kind]["alpha2"])]).any():
            p = out / f"psf_leakage_{'noisy' if kind else 'noiseless'}.png"
            plot_psf_leakage(cal.additive_bias_vs_psf(ds, fits[kind]), fits[kind], p)
            paths.append(p)
    try:
        if ds.attrs.get("estimate_kind") in ("shear", "metacal"):  # the per-galaxy solution assumes
            raise SheraError("no trends for shear or metacal estimates")  # PSF-corrected distortions
        trends = cal.shear_bias_trends(ds)
        p = out / "shear_bias_trends.png"
        plot_trends(trends, p)
        paths.append(p)
    except SheraError as exc:
        skipped.append(("shear_bias_trends.png", " ".join(str(exc).split())))
    if "mag" in ds.variables:
        try:
            p = out / "erms_magnitude.png"
            plot_erms_magnitude(cal.erms_vs_magnitude(ds), p)
            paths.append(p)
        except SheraError as exc:
            skipped.append(("erms_magnitude.png", " ".join(str(exc).split())))
    else:
        skipped.append(("erms_magnitude.png", "the store has no catalogue magnitudes (mag)"))
    if "noiseless" in ds.variables:
        p = plot_run_stamps(ds, out / "stamps.png", galaxy=galaxy)
        if p is not None:
            paths.append(p)
        else:
            skipped.append(("stamps.png", "every galaxy is flagged (pass --galaxy IDENT to draw one anyway)"))
    else:
        skipped.append(("stamps.png", "the store keeps no images (store.images: none)"))
    return paths


def _galaxy_index(ds, galaxy) -> int:
    """Index of the galaxy of IDENT ``galaxy`` in ``ds`` (SheraError naming the run's IDENTs if absent)."""
    ids = np.asarray(ds["galaxy"].values)
    hits = np.flatnonzero(ids == int(galaxy))
    if len(hits) == 0:
        shown = ", ".join(str(int(i)) for i in ids[:5]) + (", ..." if len(ids) > 5 else "")
        raise SheraError(f"galaxy {galaxy} is not in the run ({len(ids)} galaxies, IDENTs {shown}); "
                         "nothing drawn")
    return int(hits[0])


def plot_run_stamps(ds, path, *, galaxy=None):
    """Fig. 4 for one galaxy of a run: the least and the most sheared noiseless images.

    The galaxy is ``galaxy`` (IDENT) or the best-resolved unflagged one.
    """
    gflag = np.asarray(ds["galaxy_flag"].values) if "galaxy_flag" in ds.variables else None
    ids = np.asarray(ds["galaxy"].values)
    if galaxy is None:
        good = np.flatnonzero(gflag == 0) if gflag is not None else np.arange(len(ids))
        if len(good) == 0:
            return None
        gi = int(good[0])
        if "R2" in ds.variables:  # the best-resolved unflagged galaxy shows the shear best
            r2 = np.asarray(ds["R2"].isel(rotation=0).mean("shear").values)[good]
            if np.isfinite(r2).any():
                gi = int(good[np.nanargmax(r2)])
    else:
        gi = _galaxy_index(ds, galaxy)
    gsq = np.asarray(ds["g1"].values) ** 2 + np.asarray(ds["g2"].values) ** 2
    s0, s1 = int(np.argmin(gsq)), int(np.argmax(gsq))
    g = lambda s: (float(ds["g1"][s]), float(ds["g2"][s]))  # noqa: E731
    gal, label = _input_galaxy(ds, gi)
    reference = g(s0)
    imgs = ds["noiseless"].isel(galaxy=gi, rotation=0, shear=[s0, s1]).values
    if gsq[s0] > 0:  # no unsheared image in the run: simulate it (and the sheared one alike)
        pair = _unsheared_and_sheared(ds, gi, gal, g(s1))
        if pair is not None:
            imgs, reference = pair, (0.0, 0.0)
    scale = ds.attrs.get("pixel_scale") or 0.396
    if "wcs_jacobian" in ds.variables:  # the galaxy's own pixel (the square pixel of its local WCS's area)
        jacobian = np.asarray(ds["wcs_jacobian"].values[gi], float)
        if np.all(np.isfinite(jacobian)) and np.linalg.det(jacobian) != 0:
            scale = math.sqrt(abs(float(np.linalg.det(jacobian))))
    scale = float(scale)
    plot_stamps(None if gal is None else gal.image, imgs[0], imgs[1],
                cosmos_scale=0.03 if gal is None else gal.pixel_scale, ground_scale=scale, shear=g(s1),
                reference_shear=reference, title=f"galaxy {int(ids[gi])}", path=path,
                input_label=label or "input stamp")
    return pathlib.Path(path)


# ---------------------------------------------------------------------------
# validation figures (paper section 8)
# ---------------------------------------------------------------------------

def _symlog_hist(ax, values, label, color):
    v = np.asarray(values, float)
    v = v[np.isfinite(v)]
    lim = max(np.max(np.abs(v)), 1e-300)
    ax.hist(v, bins=np.linspace(-lim, lim, 41), histtype="step", color=color, label=label, lw=1.4)
    ax.axvline(np.median(v), color=color, ls="--", lw=0.8)
    ax.ticklabel_format(axis="x", style="sci", scilimits=(-2, 2))


def plot_fourier_accuracy(res, path=None):
    """Histograms of dgamma1/gamma1 and dgamma2 of the Fourier-space shear test (section 8.1)."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(9.0, 3.6))
    g1 = res["gamma"][0]
    _symlog_hist(axes[0], res["dgamma1"] / g1, "per galaxy", "C0")
    axes[0].set_xlabel(r"$\Delta\gamma_1/\gamma_1$")
    _symlog_hist(axes[1], res["dgamma2"], "per galaxy", "C1")
    axes[1].set_xlabel(r"$\Delta\gamma_2$")
    for ax in axes:
        ax.set_ylabel("galaxies")
    lo, hi = res["interval68_dg1_over_g1"]
    axes[0].set_title(f"median {res['median_dg1_over_g1']:.1e}, 68%: [{lo:.1e}, {hi:.1e}]\n"
                      "(paper: 1.6e-5, [-1.5e-3, 3.2e-3])", fontsize=8)
    axes[1].set_title(f"median {res['median_dg2']:.1e}, 68% of |.| < {res['abs68_dg2']:.1e}\n"
                      "(paper: 1.5e-6, 3.5e-4)", fontsize=8)
    fig.suptitle(f"Fourier-space shear g = {tuple(res['gamma'])}: {res['n']} galaxies", fontsize=10)
    return _finish(fig, path)


def plot_rotation_test(res, path=None):
    """Histograms of the rotation test residuals de1, de2 and d(area)/area (section 8.1)."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(9.0, 3.6))
    _symlog_hist(axes[0], res["de1"], r"$\Delta e_1$", "C0")
    _symlog_hist(axes[0], res["de2"], r"$\Delta e_2$", "C3")
    axes[0].set_xlabel(r"$e_\mathrm{rot} - e\,\exp(2i\theta)$")
    axes[0].legend(fontsize=8)
    _symlog_hist(axes[1], res["darea"], "area", "C2")
    axes[1].set_xlabel(r"$\Delta\sqrt{\det M}/\sqrt{\det M}$")
    for ax in axes:
        ax.set_ylabel("galaxies")
    axes[0].set_title(f"max |de| = {res['max_abs_de']:.1e} (paper: medians -1.3e-6, +2.6e-6)", fontsize=8)
    axes[1].set_title(f"median {res['median_darea']:.1e} (paper: -8e-7)", fontsize=8)
    fig.suptitle(f"random rotations: {res['n']} galaxies, target {res['target']}", fontsize=10)
    return _finish(fig, path)


def plot_orig_vs_rot(res, path=None):
    """The paper's Fig. 5: e_orig vs -e_rot before and after PSF correction (both components)."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(9.0, 4.3))
    for ax, (a, b, name) in zip(axes, (("e_orig", "e_rot", "observed (PSF-convolved)"),
                                       ("ec_orig", "ec_rot", "PSF-corrected (re-Gaussianization)"))):
        x, y = -np.asarray(res[b]), np.asarray(res[a])
        lim = 1.1 * max(np.max(np.abs(np.r_[x.real, x.imag, y.real, y.imag])), 0.05)
        ax.plot([-lim, lim], [-lim, lim], color="0.6", lw=0.8)
        ax.plot(x.real, y.real, "o", ms=4, label=r"$e_1$")
        ax.plot(x.imag, y.imag, "s", ms=4, mfc="none", label=r"$e_2$")
        ax.set_xlim(-lim, lim)
        ax.set_ylim(-lim, lim)
        ax.set_aspect("equal")
        ax.set_xlabel(r"$-e_\mathrm{rot}$")
        ax.set_ylabel(r"$e_\mathrm{orig}$")
        off = res["offset_observed" if a == "e_orig" else "offset_corrected"]
        ax.set_title(f"{name}\nmean (e_orig + e_rot)/2 = ({off.real:+.4f}, {off.imag:+.4f})", fontsize=8)
        ax.legend(fontsize=8, loc="upper left")
    pe = res["psf_e"]
    fig.suptitle(f"original vs 90-deg rotated, {res['n']} galaxies; PSF e = ({pe.real:+.3f}, {pe.imag:+.3f})",
                 fontsize=10)
    return _finish(fig, path)


def plot_pd_comparison(res, path=None):
    """The paper's Fig. 9: with vs without pseudo-deconvolution (e1, R2, e_tot histograms)."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(13.0, 4.2))
    res_mask = np.asarray(res["R2_pd"]) > 1.0 / 3.0
    ax = axes[0]
    x, y = np.asarray(res["e_pd"]).real, np.asarray(res["e_nopd"]).real
    some = (np.asarray(res["R2_pd"]) > 0.2) & ~res_mask
    ax.plot(x[some], y[some], ".", color="0.6", label="0.2 < R2 < 1/3")
    ax.plot(x[res_mask], y[res_mask], "o", ms=4, label="R2 > 1/3")
    lim = 1.05 * min(1.0, max(np.max(np.abs(np.r_[x[some | res_mask], y[some | res_mask]]), initial=0.1), 0.1))
    ax.set_xlim(-lim, lim)
    ax.set_ylim(-lim, lim)
    xs = np.array([-lim, lim])
    ax.plot(xs, xs, "-", color="k", lw=0.8, label="1:1")
    ax.plot(xs, res["e1_slope"] * xs, "--", color="C3", label=f"slope {res['e1_slope']:.3f} (paper 0.9)")
    ax.set_xlabel(r"$e_1$ (SHERA, pseudo-deconvolved)")
    ax.set_ylabel(r"$e_1$ (no pseudo-deconvolution)")
    ax.legend(fontsize=7)
    ax = axes[1]
    ax.plot(res["R2_pd"], res["R2_nopd"], "o", ms=3)
    xs = np.array([0.0, 1.0])
    s, c = res["r2_fit"]
    ax.plot(xs, xs, "-", color="k", lw=0.8)
    ax.plot(xs, s * xs + c, "--", color="C3",
            label=f"fit: offset {100 * res['r2_offset_at_limit']:+.1f}% at R2=1/3 (paper ~15%)")
    ax.axvline(1 / 3, color="0.6", ls=":")
    ax.set_xlabel(r"$R_2$ (SHERA)")
    ax.set_ylabel(r"$R_2$ (no pseudo-deconvolution)")
    ax.legend(fontsize=7)
    ax = axes[2]
    bins = np.linspace(0, 1, 21)
    ax.hist(np.abs(res["e_pd"])[res_mask], bins=bins, histtype="step", lw=1.4,
            label=f"SHERA, e_rms = {res['e_rms_pd']:.3f}")
    ax.hist(np.abs(res["e_nopd"])[res_mask], bins=bins, histtype="step", lw=1.4, ls="--",
            label=f"no PD, e_rms = {res['e_rms_nopd']:.3f}")
    ax.set_xlabel(r"$e_\mathrm{tot}$ (PSF-corrected, R2 > 1/3)")
    ax.set_ylabel("galaxies")
    ax.legend(fontsize=7, title="e_rms over R2 > 1/3 (paper 0.36 / 0.31)", title_fontsize=7)
    fig.suptitle(f"with vs without pseudo-deconvolution: {res['n']} galaxies ({res['n_resolved']} resolved)",
                 fontsize=10)
    return _finish(fig, path)
