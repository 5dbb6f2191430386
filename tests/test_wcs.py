"""A local WCS per galaxy: the pixel frame, shapes on the sky, the kernel against GalSim's JacobianWCS,
m and c against the square pixel, the configuration, and the PSF leakage alpha of a PSF model."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import xarray as xr
from catalogues import catalogue_with_columns, gaussian_catalogue
from extras import require

from shera_dask import calibration, kernel, streams, wcs, workflow
from shera_dask.catalog import open_catalog
from shera_dask.config import RunConfig
from shera_dask.errors import ConfigError
from shera_dask.measurement.estimators import resolve_estimator
from shera_dask.measurement.results import measure_for_store
from shera_dask.psf import KolmogorovPSF, MoffatPSF, StampPSF
from shera_dask.store import open_results

galsim = require("galsim")

import galsim_truth as gt  # noqa: E402
import psfex_files  # noqa: E402

SQUARE = np.array([[0.2, 0.0], [0.0, 0.2]])
#: a sheared pixel grid (3.6% shear of the grid, same area as SQUARE) and one rotated by 0.5 rad
SHEARED = SQUARE @ np.array([[1.04, 0.03], [0.03, 0.96]]) / math.sqrt(1.04 * 0.96 - 0.03 ** 2)
ROTATED = 0.2 * np.array([[math.cos(0.5), -math.sin(0.5)], [math.sin(0.5), math.cos(0.5)]])
#: the x and y axes exchanged (det < 0: a parity flip, as u = -RA gives)
FLIPPED = np.array([[0.0, 0.2], [0.2, 0.0]])


def _moments(sigma, e):
    """Moments (pixels^2 or arcsec^2) from an adaptive-moment size det(M)^(1/4) and distortion (e1, e2)."""
    e1, e2 = e
    c = sigma ** 2 / math.sqrt(1.0 - e1 * e1 - e2 * e2)
    return c * np.array([[1.0 + e1, e2], [e2, 1.0 - e1]])


def _distortion(m):
    return np.array([m[0, 0] - m[1, 1], 2.0 * m[0, 1]]) / (m[0, 0] + m[1, 1])


# ------------------------------------------------------------------ the pixel frame and sky shapes

def test_pixel_frame_of_square_and_general_jacobians():
    s, frame = wcs.pixel_frame(SQUARE)
    assert s == 0.2 and frame is not None and np.array_equal(frame, np.eye(2)) and wcs.is_square(frame)
    s, frame = wcs.pixel_frame(SHEARED)
    assert s == pytest.approx(0.2, rel=1e-14) and abs(np.linalg.det(frame)) == pytest.approx(1.0, rel=1e-14)
    np.testing.assert_allclose(s * frame, SHEARED, rtol=1e-15)
    s, frame = wcs.pixel_frame(FLIPPED)
    assert s == pytest.approx(0.2) and np.linalg.det(frame) == pytest.approx(-1.0)
    # nothing is converted for square pixels: the very same values come back
    values = {"e1": np.array([0.1]), "e2": np.array([0.2]), "sigma_e": np.array([0.01])}
    assert wcs.sky_group(values, np.eye(2), "distortion") is values


@pytest.mark.parametrize("jacobian", [SHEARED, ROTATED, FLIPPED])
def test_sky_distortion_of_adaptive_moments_is_galsims_sky_profile(jacobian):
    """An elliptical Gaussian on the sky drawn through galsim.JacobianWCS (no pixel, so its adaptive moments
    are exactly the profile's): its pixel-grid distortion (galsim.hsm) taken to the sky is the sky's."""
    g1, g2 = 0.12, -0.07
    profile = galsim.Gaussian(sigma=0.6).shear(g1=g1, g2=g2)
    image = profile.drawImage(nx=81, ny=81, wcs=galsim.JacobianWCS(*jacobian.ravel()), method="no_pixel").array
    e_pix = gt.adaptive_moments(image)[:2]
    frame = wcs.pixel_frame(jacobian)[1]
    e_sky = np.array(wcs.sky_distortion(e_pix[0], e_pix[1], frame))
    want = np.array([g1, g2]) * 2.0 / (1.0 + g1 * g1 + g2 * g2)
    np.testing.assert_allclose(e_sky, want, atol=2e-6)
    assert np.abs(np.subtract(e_pix, want)).max() > 0.02  # the pixel grid's own distortion was large
    # as a shear: the same shape
    s1, s2 = wcs.sky_shear(*(np.array(e_pix) / (1.0 + math.sqrt(1.0 - e_pix[0] ** 2 - e_pix[1] ** 2))), frame)
    np.testing.assert_allclose([s1, s2], [g1, g2], atol=2e-6)
    # and the moments: B M B^T is the sky's moments over s^2
    sxx, syy, sxy = wcs.sky_moments(1.0, 2.0, 0.3, frame)
    np.testing.assert_allclose([[sxx, sxy], [sxy, syy]], frame @ np.array([[1.0, 0.3], [0.3, 2.0]]) @ frame.T,
                               rtol=1e-14)


def test_shape_errors_through_the_sky_conversion():
    e1, e2 = np.array([0.1, -0.3]), np.array([0.2, 0.05])
    sig = np.array([0.05, 0.02])
    # a rotation only turns e by twice its angle: the errors stay
    rot = wcs.sky_group({"e1_corr": e1, "e2_corr": e2, "sigma_e": sig}, wcs.pixel_frame(ROTATED)[1], "distortion")
    np.testing.assert_allclose(rot["sigma_e"], sig, rtol=1e-8)
    np.testing.assert_allclose(np.hypot(rot["e1_corr"], rot["e2_corr"]), np.hypot(e1, e2), rtol=1e-12)
    # a shear of the grid: sqrt |det| of the map's derivative (central differences checked by hand)
    frame = wcs.pixel_frame(SHEARED)[1]
    out = wcs.sky_group({"e1_corr": e1, "e2_corr": e2, "sigma_e": sig}, frame, "distortion")
    h = 1e-6
    for k in range(2):
        d1 = np.subtract(wcs.sky_distortion(e1[k] + h, e2[k], frame), wcs.sky_distortion(e1[k] - h, e2[k], frame)) / (2 * h)
        d2 = np.subtract(wcs.sky_distortion(e1[k], e2[k] + h, frame), wcs.sky_distortion(e1[k], e2[k] - h, frame)) / (2 * h)
        assert out["sigma_e"][k] == pytest.approx(sig[k] * math.sqrt(abs(d1[0] * d2[1] - d1[1] * d2[0])), rel=1e-6)


@pytest.mark.parametrize("make, reference", [
    (lambda: KolmogorovPSF(0.7, 0.2, g1=0.03, g2=-0.01), lambda: galsim.Kolmogorov(fwhm=0.7).shear(g1=0.03, g2=-0.01)),
    (lambda: MoffatPSF(0.8, 0.2, beta=3.0), lambda: galsim.Moffat(beta=3.0, fwhm=0.8)),
])
@pytest.mark.parametrize("jacobian", [SHEARED, ROTATED, FLIPPED])
def test_analytic_psf_through_a_local_wcs_is_galsims(make, reference, jacobian):
    """An analytic (sky) PSF on a galaxy's pixel grid: GalSim's profile taken to image coordinates by the same
    JacobianWCS, convolved with the unit pixel; its transform at k s (rad/pixel) is ours at k (rad/arcsec)."""
    target = wcs.in_pixel_frame(make(), jacobian)
    s = target.scale
    theirs_profile = galsim.Convolve(galsim.JacobianWCS(*jacobian.ravel()).toImage(reference()), galsim.Pixel(1.0))
    rng = np.random.default_rng(3)
    kx, ky = rng.uniform(-12, 12, (2, 100))
    theirs = np.array([theirs_profile.kValue(a * s, b * s) for a, b in zip(kx, ky)])
    np.testing.assert_allclose(target.fourier(kx, ky), theirs, rtol=1e-7, atol=1e-10)
    # a stamp (a PSF of the pixel grid) keeps its samples, with the pixel of the same area
    stamp = wcs.in_pixel_frame(StampPSF(np.ones((3, 3)), 0.2), jacobian)
    assert stamp.scale == pytest.approx(s) and np.array_equal(stamp.array, np.full((3, 3), 1.0 / 9))


# ------------------------------------------------------------------ the kernel against GalSim's JacobianWCS

SHEARS = [(0.04, 0.0), (-0.04, 0.0), (0.0, 0.04), (0.0, -0.04)]


def _images(jacobian, sample, size=41):
    """Ours and GalSim's images (G, S, R, N, N) of a Tiny Tim sample on the pixel grid of ``jacobian``."""
    s, frame = wcs.pixel_frame(jacobian)
    gw = galsim.JacobianWCS(*jacobian.ravel())
    target = wcs.in_pixel_frame(KolmogorovPSF(0.7, 0.2), jacobian)
    jac = wcs.kernel_jacobians(kernel.jacobians(SHEARS, [0.0, 90.0]), frame)
    psf_sky = galsim.Kolmogorov(fwhm=0.7)
    ours, truth = [], []
    for ident, gal, hst in sample:
        image = gt.discretely_observed(gal, hst)
        ours.append(kernel.reconvolve(image, hst / hst.sum(), target, jac, pixel_scale=gt.PIXEL_SCALE,
                                      size=size).images)
        profile = gt.pixel_convolved(gal)
        truth.append([[gt.sky_truth(galsim.Convolve(gw.toImage(galsim.Convolve(
            profile.rotate(r * galsim.degrees).shear(g1=g1, g2=g2), psf_sky)), galsim.Pixel(1.0)), size, 1.0)
            for r in (0.0, 90.0)] for g1, g2 in SHEARS])
    return np.array(ours), np.array(truth), target.image(size), frame


@pytest.fixture(scope="module")
def wcs_images():
    sample = gt.tiny_tim_sample(3)
    return {name: _images(jac, sample) for name, jac in
            (("square", SQUARE), ("sheared", SHEARED), ("rotated", ROTATED), ("flipped", FLIPPED))}


def test_kernel_on_a_local_wcs_is_galsim_drawing_with_that_jacobian(wcs_images):
    """Sheared in sky coordinates, seen through the pixel grid: the kernel with A B against GalSim's truth
    drawn with the same galsim.JacobianWCS (measured: <= 1.15e-6 of the peak on every grid, the square one included)."""
    for name, (ours, truth, _, _) in wcs_images.items():
        peak = truth.max(axis=(-2, -1), keepdims=True)
        err = np.abs(ours - truth) / peak
        assert err.max() <= 2e-6, (name, err.max())
        de = [np.subtract(gt.adaptive_moments(a)[:2], gt.adaptive_moments(b)[:2])
              for a, b in zip(ours.reshape(-1, 41, 41), truth.reshape(-1, 41, 41))]
        assert np.abs(de).max() <= 1e-6, (name, np.abs(de).max())


def _shear_bias(e):
    """m1, m2, c1, c2 of pair-averaged shapes e (G, S, R, 2), written out from the paper (section 9):
    E:erms-nonoise e_rms^2 = 1/2 sum w (e1^2 + e2^2) / sum w, S_sh = 1 - e_rms^2, E:shearest
    gamma_hat = sum w (e_orig + e_rot) / (4 S_sh sum w) (w = 1), and per component the line through the
    +-g shear pair (E:calibbias: gamma_hat - gamma = m gamma + c)."""
    s_sh = 1.0 - 0.5 * np.mean(np.sum(e ** 2, axis=-1))
    gamma_hat = e.sum(axis=2).mean(axis=0) / (4.0 * s_sh)  # (S, 2)
    g = SHEARS[0][0]
    m1 = (gamma_hat[0, 0] - gamma_hat[1, 0]) / (2 * g) - 1.0
    m2 = (gamma_hat[2, 1] - gamma_hat[3, 1]) / (2 * g) - 1.0
    c1 = 0.5 * (gamma_hat[0, 0] + gamma_hat[1, 0])
    c2 = 0.5 * (gamma_hat[2, 1] + gamma_hat[3, 1])
    return np.array([m1, m2, c1, c2])


def _measured(images, psf_image, frame, convert=True):
    """REGAUSS estimates (G, S, R, 2) of images (G, S, R, N, N), on the sky (or on the pixel grid)."""
    est = resolve_estimator("regauss")
    out = []
    for stack in images:
        values = measure_for_store(est, stack[:, :, None], psf_image, 0.0)
        if convert:
            values = wcs.sky_group(values, frame, est.kind)
        out.append(np.stack([values["e1_corr"][..., 0], values["e2_corr"][..., 0]], axis=-1))
    return np.array(out)


def test_calibrated_m_and_c_on_a_sheared_or_rotated_grid_are_the_square_pixels(wcs_images):
    """The same galaxies sheared by g on the sky and measured (REGAUSS, shapes taken to the sky) give the square
    pixel's m and c -- ours and GalSim's truth alike (measured, 3 galaxies: |dm| <= 2.7e-4, |dc| <= 6.3e-5 against
    the square pixel, whose m1, m2 are -0.115, +0.162 for these three; ours vs truth <= 2e-6).  Left on the pixel
    grid (the mutation "no sky conversion") the sheared grid's c is -0.032, the rotated grid's m1 0.46 and the
    flipped grid's 1.8 off."""
    biases = {}
    for name, (ours, truth, psf_image, frame) in wcs_images.items():
        biases[name] = {"ours": _shear_bias(_measured(ours, psf_image, frame)),
                        "truth": _shear_bias(_measured(truth, psf_image, frame))}
        if name != "square":
            biases[name]["raw"] = _shear_bias(_measured(truth, psf_image, frame, convert=False))
    square = biases["square"]["truth"]
    for name, b in biases.items():
        np.testing.assert_allclose(b["ours"], b["truth"], rtol=0, atol=5e-6, err_msg=name)
        dm, dc = np.abs(b["truth"][:2] - square[:2]).max(), np.abs(b["truth"][2:] - square[2:]).max()
        assert dm <= 1e-3 and dc <= 5e-4, (name, dm, dc)
    # without the sky conversion the WCS shows: c for the sheared grid, m for the rotated one
    assert np.abs(biases["sheared"]["raw"][2:] - square[2:]).max() > 0.02
    assert np.abs(biases["rotated"]["raw"][:2] - square[:2]).max() > 0.3


# ------------------------------------------------------------------ configuration

def _wcs(**changes):
    spec = {"dudx": 0.2, "dudy": 0.004, "dvdx": {"uniform": [-0.003, 0.003]}, "dvdy": {"normal": [0.2, 0.002]}}
    spec.update(changes)
    return {k: v for k, v in spec.items() if v is not None}


@pytest.mark.parametrize("spec, message", [
    (_wcs(dvdy=None), "'target.wcs': needs all of dudx, dudy, dvdx, dvdy .*missing dvdy"),
    (_wcs(dudxx=0.1), "'target.wcs.dudxx': unknown key \\(did you mean 'dudx'\\?\\)"),
    (_wcs(dudx={"uniform": [0.3, 0.1]}), "'target.wcs.dudx': uniform \\[low, high\\] needs low <= high"),
    (_wcs(dudy=True), "'target.wcs.dudy': must be a number"),
    ({"dudx": 0.2, "dudy": 0.4, "dvdx": 0.1, "dvdy": 0.2}, "'target.wcs': local WCS Jacobian .* is singular"),
    ([0.2, 0, 0, 0.2], "'target.wcs': expected a mapping"),
])
def test_wcs_key_errors(spec, message):
    with pytest.raises(ConfigError, match=message):
        RunConfig.from_dict({"target": {"psf": {"kind": "kolmogorov", "fwhm": 0.7}, "wcs": spec}})


def test_the_wcs_replaces_the_psf_scale():
    with pytest.raises(ConfigError, match="'target.psf.scale': target.wcs gives the pixel geometry"):
        RunConfig.from_dict({"target": {"psf": {"kind": "kolmogorov", "fwhm": 0.7, "scale": 0.2},
                                        "wcs": _wcs()}})
    cfg = RunConfig.from_dict({"target": {"wcs": {"dudx": 0.2, "dudy": 0.01, "dvdx": 0.0, "dvdy": 0.2}}})
    assert cfg.target.psf == {"kind": "kolmogorov", "fwhm": 0.7} and cfg.target.scale == pytest.approx(0.2)
    with pytest.raises(ConfigError, match="each galaxy has its own pixel grid"):
        cfg.target_psf()


def _config(tmp, **changes):
    d = {"catalog": "bundled", "galaxies": 6, "target": {"psf": {"kind": "kolmogorov", "fwhm": 0.8}, "wcs": _wcs(),
                                                          "stamp_size": 33},
         "shears": [[0.02, 0.0], [-0.02, 0.0], [0.0, 0.02], [0.0, -0.02]], "rotations": [0, 90],
         "noise": {"kind": "none"}, "seed": 4, "batch_size": 3, "out": str(tmp / "wcs.zarr")}
    for key, value in changes.items():
        if key in ("wcs", "psf", "stamp_size"):
            d["target"][key] = value
        else:
            d[key] = value
    return RunConfig.from_dict(d)


def test_wcs_entries_per_galaxy_from_the_seed_or_a_column(tmp_path):
    from shera_dask.streams import rng_for

    cat = open_catalog("bundled")
    rows = np.arange(6)
    given = (_config(tmp_path)).conditions().for_batch(cat, rows, rows)
    for c, ident in zip(given, cat.ids[:6]):
        assert c.wcs[0, 0] == 0.2 and c.wcs[0, 1] == 0.004
        assert c.wcs[1, 0] == rng_for(4, int(ident), streams.WCS_STREAM, 2).uniform(-0.003, 0.003)
        assert c.wcs[1, 1] == rng_for(4, int(ident), streams.WCS_STREAM, 3).normal(0.2, 0.002)
        assert c.target.frame is not None and c.target.scale == pytest.approx(math.sqrt(abs(np.linalg.det(c.wcs))))
    assert len({c.wcs[1, 0] for c in given}) == 6
    # a column (case-insensitive); a typo is refused with a suggestion before anything is written
    path = catalogue_with_columns(tmp_path / "cat.fits", n=6, PIX_DVDX=np.linspace(-0.01, 0.01, 6))
    cfg = _config(tmp_path, catalog=path, wcs=_wcs(dvdx="pix_dvdx"))
    given = cfg.conditions().for_batch(open_catalog(path), rows, rows)
    np.testing.assert_array_equal([c.wcs[1, 0] for c in given], np.linspace(-0.01, 0.01, 6))
    bad = _config(tmp_path, catalog=path, wcs=_wcs(dvdx="PIX_DVDY"))
    with pytest.raises(ConfigError, match=r"^config key 'target.wcs.dvdx': the catalogue has no column 'PIX_DVDY'; "
                                          r"did you mean 'PIX_DVDX'\?"):
        workflow.run(bad, progress=False, client=object())
    assert not (tmp_path / "wcs.zarr").exists()


def test_a_singular_drawn_jacobian_costs_only_its_galaxy(tmp_path, client2):
    path = catalogue_with_columns(tmp_path / "cat.fits", n=6, DUDX=[0.2, 0.0, 0.2, 0.2, np.nan, 0.2])
    cfg = _config(tmp_path, catalog=path, wcs=_wcs(dudx="dudx", dudy=0.0, dvdx=0.0, dvdy=0.2), galaxies=6)
    summary = workflow.run(cfg, client=client2, progress=False)
    ds = xr.open_zarr(cfg.out)
    flags = ds.galaxy_flag.values
    assert (flags[[1, 4]] & workflow.GALAXY_FLAGS["INPUT_ERROR"]).all()
    messages = dict(summary.errors)
    assert "singular" in messages[int(ds.galaxy[1])] and "not finite" in messages[int(ds.galaxy[4])]
    good = [0, 2, 3, 5]
    assert np.isfinite(ds.noiseless.values[good]).all()
    np.testing.assert_array_equal(ds.wcs_jacobian.values[1], [[0.0, 0.0], [0.0, 0.2]])
    assert ds.attrs["pixel_scale"] is None and json.loads(ds.attrs["target_wcs"])["dudx"] == "dudx"


def test_workflow_on_a_sheared_grid_gives_the_square_pixels_m_and_c_and_psf_on_the_sky(tmp_path, client2):
    """Bundled galaxies, a fixed sheared WCS against square pixels of the same area: m and c (fit_shear_bias,
    bootstrap errors) agree within errors (measured |dm| ~ 1e-4, |dc| ~ 1e-4 against errors ~1e-2 and ~1e-3);
    the round Kolmogorov PSF is round on the sky, though not on the sheared pixel grid; `shera-dask measure`
    on the store gives the run's own (sky) shapes."""
    from shera_dask.remeasure import measure_store

    sheared = {"dudx": float(SHEARED[0, 0]), "dudy": float(SHEARED[0, 1]), "dvdx": float(SHEARED[1, 0]),
               "dvdy": float(SHEARED[1, 1])}
    common = dict(galaxies=12, batch_size=6, stamp_size=41)
    runs = {}
    for name, spec in (("square", None), ("sheared", sheared)):
        psf = {"kind": "kolmogorov", "fwhm": 0.7} if spec else {"kind": "kolmogorov", "fwhm": 0.7, "scale": 0.2}
        cfg = _config(tmp_path / name, psf=psf, wcs=spec, measurement={"estimators": ["regauss", "ksb"]}, **common)
        workflow.run(cfg, client=client2, progress=False)
        runs[name] = (cfg, open_results(cfg.out))
    cuts = calibration.Cuts(r2_min=0.2, galaxy_flags=False)  # the same galaxies in both runs
    fits = {name: calibration.fit_shear_bias(ds, n_bootstrap=200, cuts=cuts) for name, (_, ds) in runs.items()}
    assert int(fits["square"].n_galaxies) == int(fits["sheared"].n_galaxies) >= 8
    for key in ("m1", "m2", "c1", "c2"):
        a, b = float(fits["square"][key]), float(fits["sheared"][key])
        # (the square pixel's c is 0 to 2e-12 by symmetry, with as small an error: the sheared grid's error counts)
        err = max(float(fits["square"][f"{key}_err"]), float(fits["sheared"][f"{key}_err"]))
        assert abs(a - b) <= 2 * err, (key, a, b, err)
    ds = runs["sheared"][1]
    np.testing.assert_allclose(ds.wcs_jacobian.values, np.broadcast_to(SHEARED, (12, 2, 2)), rtol=1e-15)
    # round on the sky but for the pixel, which is sheared there: its 1/12 px^2 against the PSF's ~2.3 px^2 leave
    # a few per cent of the grid's distortion (measured |e| = 3.6e-3), where the pixel grid itself sees 0.08
    on_grid = workflow.psf_moments(ds.target_psf.values[0], 0.2)
    grid_e = math.hypot(on_grid["psf_e1"], on_grid["psf_e2"])
    sky_e = np.hypot(ds.psf_e1.values, ds.psf_e2.values)
    assert grid_e > 0.06 and sky_e.max() < 0.06 * grid_e, (grid_e, sky_e.max())
    assert ds.attrs["target_wcs"] == json.dumps(sheared) and ds.attrs["pixel_scale"] == pytest.approx(0.2)
    # KSB's shears on the sky; `shera-dask measure` of the store converts them as the run did
    out = runs["sheared"][0].out
    run_ksb = xr.open_zarr(out, group="measurements/ksb").load()
    measure_store(out, "ksb", overwrite=True, client=client2, progress=False)
    again = xr.open_zarr(out, group="measurements/ksb")
    for key in ("g1_corr", "g2_corr", "sigma_e", "e1", "Mxy"):
        np.testing.assert_array_equal(again[key].values, run_ksb[key].values, err_msg=key)
    assert float(fits["sheared"].m1) == pytest.approx(float(fits["square"].m1), abs=1e-3)


# ------------------------------------------------------------------ PSF leakage of a PSF model

@pytest.fixture(scope="module")
def leakage_inputs(tmp_path_factory):
    folder = tmp_path_factory.mktemp("leakage")
    catalogue = gaussian_catalogue(folder, n=24, sigma=0.25)

    def profile(x, y):  # one size, a distortion varying across the chip (|e| up to ~0.1)
        tx = (x - psfex_files.ZERO[0]) / psfex_files.SCALE[0]
        ty = (y - psfex_files.ZERO[1]) / psfex_files.SCALE[1]
        return galsim.Gaussian(fwhm=0.8).shear(g1=0.08 * tx, g2=0.08 * ty)

    return catalogue, psfex_files.write_varying_model(folder / "leaky.psf", profile=profile)


@pytest.mark.parametrize("grid", ["square", "sheared"])
def test_psf_leakage_alpha_of_raw_moments_is_recovered(tmp_path, client2, leakage_inputs, grid):
    """Gaussian galaxies through a PSFEx model of Gaussians whose ellipticity varies across the chip, at random
    positions.  The observed (uncorrected) distortion of a Gaussian galaxy convolved with a Gaussian PSF is
    e = (T_gal e_gal + T_psf e_psf) / (T_gal + T_psf), so its pair estimate sum_r e_r / (4 S_sh) leaks
    alpha = T_psf / (2 T_obs S_sh) of the PSF distortion, with T = Mxx + Myy and S_sh = 1 - e_rms^2 (section 9;
    T from galsim.hsm on the stored images, on the sky of the grid).  The fit recovers it (measured: predicted
    0.3263, fitted 0.3266 +- 0.0005 and 0.3269 +- 0.0004 on square pixels; 0.3271 vs 0.3285 +- 0.0008 and
    0.3276 +- 0.0009 on the sheared grid); re-Gaussianization removes it (|alpha| <= 9e-8)."""
    catalogue, model = leakage_inputs
    psf = {"kind": "psfex", "path": model, "x": {"uniform": [1, 2048]}, "y": {"uniform": [1, 4096]}}
    jacobian = SQUARE if grid == "square" else SHEARED
    if grid == "square":
        psf["scale"] = 0.2
        spec = None
    else:
        spec = {k: float(v) for k, v in zip(wcs.WCS_KEYS, jacobian.ravel())}
    cfg = _config(tmp_path, catalog=catalogue, psf=psf, wcs=spec, stamp_size=41, galaxies=None, batch_size=8,
                  shears=[[0.03, 0.0], [-0.03, 0.0], [0.0, 0.03], [0.0, -0.03]])
    workflow.run(cfg, client=client2, progress=False)
    ds = open_results(cfg.out)
    assert np.ptp(ds.psf_e1.values) > 0.1 and np.ptp(ds.psf_e2.values) > 0.1
    regauss = calibration.fit_shear_bias(ds, n_bootstrap=100)
    assert abs(float(regauss.alpha1)) < 1e-5 and abs(float(regauss.alpha2)) < 1e-5
    raw = calibration.fit_shear_bias(ds.assign(e1_corr=ds.e1, e2_corr=ds.e2), n_bootstrap=200)

    # the prediction, from galsim.hsm's adaptive moments of the stored images and PSFs
    frame = jacobian / math.sqrt(abs(np.linalg.det(jacobian)))
    def sky_moments(image):
        res = galsim.hsm.FindAdaptiveMom(galsim.Image(np.ascontiguousarray(image, float)), hsmparams=gt.HSM_PARAMS)
        return frame @ _moments(res.moments_sigma, (res.observed_shape.e1, res.observed_shape.e2)) @ frame.T
    images = ds.noiseless.values
    ratio, shapes = [], []
    for k in range(images.shape[0]):
        t_psf = np.trace(sky_moments(ds.target_psf.values[k]))
        for img in images[k].reshape(-1, 41, 41):
            m = sky_moments(img)
            ratio.append(t_psf / np.trace(m))
            shapes.append(_distortion(m))
    s_sh = 1.0 - 0.5 * np.mean(np.sum(np.square(shapes), axis=1))
    alpha = np.mean(ratio) / (2.0 * s_sh)
    for c in (1, 2):
        got, err = float(raw[f"alpha{c}"]), float(raw[f"alpha{c}_err"])
        assert abs(got - alpha) <= 3 * err + 0.005 * alpha, (c, got, err, alpha)
    assert 0.25 < alpha < 0.4
