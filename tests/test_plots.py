"""Tests of shera_dask.plots: every figure is drawn, written and not blank; `shera-dask plot`."""

import numpy as np
import pytest

from extras import require

require("matplotlib")
import matplotlib.image as mpimg  # noqa: E402

from shera_dask import calibration as cal, plots, store  # noqa: E402
from shera_dask.cli import main  # noqa: E402
from shera_dask.testing import synthetic_measurements  # noqa: E402


def _check_png(path, min_colours=50):
    """The PNG exists and has real content: many distinct pixel values, not a blank canvas."""
    assert path.is_file() and path.stat().st_size > 10_000
    img = mpimg.imread(path)[..., :3]
    flat = (img.reshape(-1, 3) * 255).astype(int)
    distinct = len(np.unique(flat[:, 0] * 65536 + flat[:, 1] * 256 + flat[:, 2]))
    assert distinct >= min_colours
    assert (img.mean(axis=2) < 0.5).mean() > 0.002  # some dark ink: axes, markers, text


def _gaussian(n, sigma, e1=0.0, scale=1.0):
    y, x = np.mgrid[:n, :n] - n // 2
    return np.exp(-0.5 * ((x / (1 + e1)) ** 2 + (y / (1 - e1)) ** 2) / sigma ** 2) * scale


@pytest.fixture(scope="module")
def noisy_ds():
    return synthetic_measurements(800, m=(-0.02, -0.02), c=(3e-4, 3e-4), n_realizations=2, seed=2,
                                      m_of_r2=lambda r2: -0.08 * (r2 - 0.3) * (1 - r2))


def test_stamp_triptych(tmp_path):
    cosmos = _gaussian(101, 8.0, 0.3)
    ground, sheared = _gaussian(25, 2.5), _gaussian(25, 2.5, 0.05)
    fig = plots.plot_stamps(cosmos, ground, sheared, shear=(0.05, 0), path=tmp_path / "stamps.png")
    assert len(fig.axes) == 4 + 4  # four panels, four colour bars
    _check_png(tmp_path / "stamps.png")
    fig = plots.plot_stamps(None, ground, sheared, path=tmp_path / "no_cosmos.png")
    assert len(fig.axes) == 6


def test_shear_fit_figure(tmp_path, noisy_ds):
    res = cal.fit_shear_bias(noisy_ds, n_bootstrap=100)
    fig = plots.plot_shear_fit(res, tmp_path / "fit.png")
    assert len(fig.axes) == 3
    # the fit line drawn is the fitted m, c
    line = fig.axes[1].get_lines()[-2]
    x, y = line.get_data()
    assert np.allclose(y, float(res["m1"]) * x + float(res["c1"]))
    _check_png(tmp_path / "fit.png")


def test_trend_and_erms_figures(tmp_path, noisy_ds):
    plots.plot_trends(cal.shear_bias_trends(noisy_ds), tmp_path / "trends.png")
    _check_png(tmp_path / "trends.png")
    plots.plot_erms_magnitude(cal.erms_vs_magnitude(noisy_ds), tmp_path / "erms.png")
    _check_png(tmp_path / "erms.png")


def test_psf_leakage_figure(tmp_path):
    ds = synthetic_measurements(1500, m=(-0.02, -0.02), c=(3e-4, 3e-4), alpha=(0.08, -0.05), psf_e=0.03,
                                    seed=3)
    res = cal.fit_shear_bias(ds, n_bootstrap=100)
    fig = plots.plot_psf_leakage(cal.additive_bias_vs_psf(ds, res), res, tmp_path / "leak.png")
    assert len(fig.axes) == 4  # two components, each with its histogram axis
    # the line drawn is the fitted c + alpha e_PSF
    x, y = next(line for line in fig.axes[0].get_lines() if len(line.get_xdata()) == 50).get_data()
    assert np.allclose(y, float(res["c1"]) + float(res["alpha1"]) * x)
    _check_png(tmp_path / "leak.png")
    # Fig. 7 then shows the intercepts the m, c line is fitted to: gamma_hat - alpha <e_PSF>
    fit = plots.plot_shear_fit(res)
    shown = fit.axes[1].containers[0].lines[0].get_ydata()
    g = res["gamma"].values[:, 0]
    expect = res["gamma_hat"].values[:, 0] - float(res["alpha1"]) * res["psf_e_mean"].values[:, 0] - g
    np.testing.assert_allclose(shown, expect, rtol=1e-12)
    # plot_run draws it for runs whose PSF ellipticity varies (and only for those)
    names = [p.name for p in plots.plot_run(ds, tmp_path / "run", n_bootstrap=50)]
    assert "psf_leakage_noiseless.png" in names
    _check_png(tmp_path / "run" / "psf_leakage_noiseless.png")


def test_plot_command_on_a_store(tmp_path, capsys, noisy_ds):
    ds = noisy_ds.copy()
    n = ds.sizes["galaxy"]
    img = np.broadcast_to(_gaussian(21, 2.0), (n, ds.sizes["shear"], 2, 21, 21)).astype(np.float32).copy()
    img[:, :, :, 10, 11] += np.linspace(0, 0.2, ds.sizes["shear"])[None, :, None]
    ds["noiseless"] = (("galaxy", "shear", "rotation", "y", "x"), img)
    ds.attrs[store.STORE_MARKER] = store.LAYOUT_VERSION
    path = tmp_path / "run.zarr"
    ds.chunk({"galaxy": 200}).to_zarr(str(path), mode="w", consolidated=False)
    store.finalize(path)
    assert main(["plot", str(path), "--out", str(tmp_path / "figs"), "--bootstrap", "50"]) == 0
    printed = capsys.readouterr().out.split()
    names = sorted(p.split("/")[-1] for p in printed)
    assert names == ["erms_magnitude.png", "shear_bias_trends.png", "shear_fit_noiseless.png",
                     "shear_fit_noisy.png", "stamps.png"]
    for p in printed:
        _check_png(tmp_path / "figs" / p.split("/")[-1])


def test_trends_without_any_sersic_index_have_no_sersic_panel(noisy_ds):
    """A run none of whose galaxies has a Sérsic fit (sersic_n all NaN: e.g. bundled cosmos26
    galaxies, where only 100533 has one) gets the R2 and |e| panels, no empty Sérsic n one."""
    ds = noisy_ds.assign(sersic_n=noisy_ds["sersic_n"] * np.nan)
    trends = cal.shear_bias_trends(ds)
    assert trends["sersic_n"]["count"].values.sum() == 0
    fig = plots.plot_trends(trends)
    labels = [ax.get_xlabel() for ax in fig.axes if ax.get_legend() is not None]
    assert labels == [plots._TREND_LABELS["R2"], plots._TREND_LABELS["e"]]


def test_trend_band_is_one_box_per_bin_and_the_legend_hides_nothing(noisy_ds):
    from matplotlib.collections import PolyCollection

    trends = cal.shear_bias_trends(noisy_ds)
    fig = plots.plot_trends(trends)
    fig.canvas.draw()
    names = [n for n in ("R2", "e", "sersic_n") if n in trends]
    main_axes = [ax for ax in fig.axes if ax.get_legend() is not None]
    assert len(main_axes) == len(names) == 3
    assert [ax.get_xlabel() for ax in main_axes][-1] == "Sérsic $n$"
    for ax, name in zip(main_axes, names):
        t = trends[name]
        good = np.flatnonzero(np.asarray(t["count"].values) > 0)
        edges = np.asarray(t[f"{name}_edges"].values)
        boxes = [c for c in ax.collections if isinstance(c, PolyCollection)]
        assert len(boxes) == len(good)  # not one polygon joining the bins
        for box, k in zip(boxes, good):
            xs = box.get_paths()[0].vertices[:, 0]
            assert xs.min() == pytest.approx(edges[k]) and xs.max() == pytest.approx(edges[k + 1])
        legend = ax.get_legend().get_window_extent()
        assert legend.y0 >= ax.get_window_extent().y1 - 1  # above the axes, over no data point


def test_stamp_panels_say_what_they_show():
    fig = plots.plot_stamps(_gaussian(101, 8.0, 0.3), _gaussian(25, 2.5), _gaussian(25, 2.5, 0.05),
                            shear=(0.05, 0.0), reference_shear=(0.0, 0.0), input_label="AEGIS (HST F814W)")
    titles = [ax.get_title() for ax in fig.axes if ax.get_title()]
    assert titles == ["AEGIS (HST F814W)", "simulated, unsheared", "simulated, g=(+0.050, +0.000)",
                      "difference (shear effect)"]
    assert plots._survey_label("aegis") == "AEGIS (HST F814W)"
    assert plots._survey_label("cosmos26") == plots._survey_label("shera147246") == "COSMOS (HST F814W)"


def test_run_stamps_show_the_unsheared_galaxy(tmp_path):
    """A run without g = 0: the reference panel is simulated unsheared, the sheared one equals the store's."""
    from distributed import Client

    from shera_dask import workflow
    from shera_dask.config import RunConfig

    config = RunConfig.from_dict({"galaxies": 2, "target": {"psf": {"kind": "kolmogorov", "fwhm": 0.8, "scale": 0.2},
                                                            "stamp_size": 33},
                                  "shears": [[0.02, 0.0], [0.0, 0.05]], "noise": {"kind": "none"},
                                  "out": str(tmp_path / "s.zarr")})
    with Client(processes=False, n_workers=1, threads_per_worker=1, dashboard_address=None) as client:
        workflow.run(config, client=client, progress=False)
    ds = store.open_results(config.out)
    gal, label = plots._input_galaxy(ds, 0)
    assert label == "COSMOS (HST F814W)"
    unsheared, sheared = plots._unsheared_and_sheared(ds, 0, gal, (0.0, 0.05))
    stored = ds.noiseless.isel(galaxy=0, rotation=0, shear=1).values
    np.testing.assert_allclose(sheared, stored, rtol=0, atol=1e-6 * stored.max())
    assert np.abs(unsheared - ds.noiseless.isel(galaxy=0, rotation=0, shear=0).values).max() > 1e-3 * stored.max()
    path = plots.plot_run_stamps(ds, tmp_path / "stamps.png")
    _check_png(path)
