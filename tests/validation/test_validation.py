"""Tests of shera_dask.validation (paper section 8) and `shera-dask validate`."""

import json
import re

import numpy as np
import pytest

from shera_dask import kernel
from shera_dask import validation as V
from shera_dask.calibration import sheared_distortion
from shera_dask.catalog import open_catalog
from shera_dask.cli import main
from shera_dask.errors import InputError
from shera_dask.psf import KolmogorovPSF


@pytest.fixture(scope="module")
def bright():
    """The 12 brightest bundled galaxies (the faint ones are mostly unresolved)."""
    cat = open_catalog("bundled")
    order = np.argsort(np.asarray(cat.table["mag"], float))
    return cat.subset(np.sort(order[:12]))


def _gaussian(n, cov):
    y, x = np.mgrid[:n, :n] - n // 2
    inv = np.linalg.inv(cov)
    return np.exp(-0.5 * (inv[0, 0] * x * x + 2 * inv[0, 1] * x * y + inv[1, 1] * y * y))


def test_fourier_power_of_a_gaussian_and_its_shear():
    # elliptical Gaussian stamp (sigma ~ 6 px) observed through a round Gaussian PSF (sigma 1.2 px):
    # in the filter's pass band P(k) is the transform of the deconvolved galaxy, of covariance
    # M - 1.44 I, so |P|^2 ~ exp(-k^T (M - 1.44 I) k) has the distortion -e of that covariance
    e_obs = 0.3 + 0.2j
    t = 2 * 36.0
    cov = np.array([[t * (1 + e_obs.real), t * e_obs.imag], [t * e_obs.imag, t * (1 - e_obs.real)]]) / 2
    gal = _gaussian(121, cov)
    psf = _gaussian(41, np.eye(2) * 1.2 ** 2)
    psf /= psf.sum()
    intrinsic = cov - 1.44 * np.eye(2)
    e_gal = (intrinsic[0, 0] - intrinsic[1, 1] + 2j * intrinsic[0, 1]) / np.trace(intrinsic)
    g = 0.02
    jac = kernel.jacobians([(0, 0), (g, 0)], [0.0])[:, 0]
    e, _, ok = V.adaptive_shape(V.fourier_space_power(gal, psf, jac))
    assert ok.all()
    assert abs(e[0] + e_gal) < 1e-6
    # the Fourier image is sheared by -g, exactly
    assert abs(e[1] - sheared_distortion(e[0], -g)) < 1e-9
    # a wrong shear is seen: power made with g = 0.021, expectation for 0.02
    wrong = V.fourier_space_power(gal, psf, kernel.jacobians([(0.021, 0)], [0.0])[:, 0])
    ew, _, _ = V.adaptive_shape(wrong)
    diff = ew[0] - sheared_distortion(e[0], -g)
    dg = -V.shear_response_inverse(e[0], -g) @ np.array([diff.real, diff.imag])
    assert dg[0] / g == pytest.approx(0.05, abs=1e-3) and abs(dg[1]) < 1e-6


def test_fourier_accuracy_on_bundled_galaxies(bright):
    res = V.fourier_shear_accuracy(bright)
    assert res["n"] == len(bright)
    assert abs(res["median_dg1_over_g1"]) <= V.THRESHOLDS["fourier_abs_median_dg1_over_g1"]
    assert max(map(abs, res["interval68_dg1_over_g1"])) <= V.THRESHOLDS["fourier_68_abs_dg1_over_g1"]
    assert res["abs68_dg2"] <= V.THRESHOLDS["fourier_68_abs_dg2"]


def test_rotation_test_exact_for_round_psf_and_sees_the_square_pixel(bright):
    res = V.rotation_test(bright, seed=3)
    assert res["n"] == len(bright)
    assert res["max_abs_de"] <= V.THRESHOLDS["rotation_abs_de"]
    assert abs(res["median_darea"]) < 1e-7
    # a square pixel is not rotation invariant: the same test then fails, as it should
    pix = V.rotation_test(bright, seed=3, target=KolmogorovPSF(1.4, 0.396))
    assert np.median(np.hypot(pix["de1"], pix["de2"])) > 1e-6


def test_suite_report_figures_and_numbers(tmp_path, bright):
    res = V.run_validation(tmp_path, catalog=bright, tests=("orig_rot", "pd"))
    assert res["passed"], res["checks"]
    o, p = res["orig_rot"], res["pd"]
    # before correction the pairs share the PSF's additive shape, after it they do not
    assert np.sign(o["offset_observed"].real) == np.sign(o["psf_e"].real)
    assert abs(o["offset_corrected"]) < 0.2 * abs(o["offset_observed"])
    # without pseudo-deconvolution: rounder and larger (paper section 8.3)
    assert p["e_rms_nopd"] < p["e_rms_pd"] and p["e1_slope"] < 1 and p["r2_offset_at_limit"] > 0
    report = (tmp_path / "report.md").read_text()
    for row in res["checks"]:
        assert row["quantity"] in report
    assert json.loads((tmp_path / "results.json").read_text())["passed"] is True
    import matplotlib.image as mpimg

    for name in ("orig_rot", "pd"):
        png = tmp_path / f"validation_{name}.png"
        assert png.stat().st_size > 20_000 and f"({png.name})" in report
        img = mpimg.imread(png)[..., :3]
        assert img.std() > 0.05 and (img.mean(axis=2) < 0.5).mean() > 0.002


#: the paper's unwhitened shear from the sheared COSMOS noise, dgamma/gamma ~ 0.01 (section 8.5)
PAPER_NOISE_SHEAR = V.PAPER["noise_dgamma_over_gamma"]


def test_noise_step_and_cli(tmp_path, bright, capsys):
    res = V.run_validation(tmp_path / "noise", catalog=bright, tests=("noise",), noise_realizations=1,
                           figures=False)
    assert not res["errors"] and res["noise"]["unwhitened"]["n_used"] >= 2
    rows = [r for r in res["checks"] if r["test"].startswith("sheared COSMOS noise")]
    assert len(rows) == 4
    # the step is section 8.5's function on these galaxies with the realisations and seed asked for
    from shera_dask.validation import cosmos_noise_shear_validation

    direct = cosmos_noise_shear_validation(bright, realizations=1, seed=0)
    assert res["noise"]["idents"] == direct["idents"] == [int(i) for i in bright.ids]
    for kind in ("unwhitened", "whitened"):
        d, e = res["noise"][kind], direct[kind]
        assert d["n_galaxies"] == 12 and d["n_used"] == e["n_used"] >= 2
        for a in ("1", "2"):
            value, err = d[f"dgamma{a}_over_gamma"], d[f"dgamma{a}_over_gamma_err"]
            assert (value, err) == (e[f"dgamma{a}_over_gamma"], e[f"dgamma{a}_over_gamma_err"])
            # the report row shows these numbers
            (row,) = [r for r in rows if r["quantity"] == f"dgamma{a}/gamma ({kind}, {d['n_used']} galaxies)"]
            assert row["value"] == f"{value:.2e} +- {err:.1e}"
            if kind == "whitened":
                # whitened sheared noise induces no shear (section 8.5); measured within 1.2 sigma
                assert 0 < err and abs(value) < 4 * err, (a, value, err)
            else:
                # unwhitened: too small to detect here (dgamma1 1.1e-3 +- 1.0e-3; 1.2e-4 +- 1.7e-4 with 16
                # realisations), but below the paper's ~1e-2 at 3 sigma (|value| + 3 err measured
                # 4.1e-3, 4.9e-3); COSMOS noise of 10x its variance gives 1.0e-2 +- 9.4e-3 and fails
                assert abs(value) + 3 * err < PAPER_NOISE_SHEAR, (a, value, err)
    assert main(["validate", "--out", str(tmp_path / "cli"), "--galaxies", "3", "--tests", "fourier,rotation",
                 "--no-figures"]) == 0
    out = capsys.readouterr().out
    assert "median dg1/g1" in out and "paper" in out and (tmp_path / "cli" / "report.md").is_file()
    assert "sheared COSMOS noise" in (tmp_path / "noise" / "report.md").read_text()
    # too few galaxies for the noise statistic: the test is marked not run (not an error, not hidden)
    few = V.run_validation(tmp_path / "few", catalog=bright.subset(np.arange(1)), tests=("noise",),
                           noise_realizations=1, figures=False)
    assert not few["errors"] and few["passed"] is True
    assert few["skipped"]["noise"].startswith("not run (too few galaxies): cosmos_noise_shear_test: only")
    assert "- noise: not run (too few galaxies): cosmos_noise_shear_test" in (tmp_path / "few" / "report.md").read_text()
    assert main(["validate", "--out", str(tmp_path / "bad"), "--tests", "nonsense"]) == 2
    with pytest.raises(InputError):
        V.run_validation(tmp_path / "bad2", tests=("nonsense",))


def test_validate_with_too_few_galaxies_marks_tests_not_run(tmp_path, capsys):
    from shera_dask.cli import main

    out = tmp_path / "v"
    rc = main(["validate", "--galaxies", "3", "--tests", "orig_rot,pd", "--out", str(out)])
    text = capsys.readouterr()
    assert "Traceback" not in text.err and rc == 0, text
    report = (out / "report.md").read_text()
    assert "not run (too few galaxies)" in report and "**NO**" not in report
    assert "FAIL" not in text.out and "not run (too few galaxies)" in text.out
    # no long silent phase: a line as each test starts
    assert "shera-dask validate: opening the catalogue 'bundled'" in text.err
    assert "shera-dask validate: original vs rotated shapes (8.2.3)" in text.err
    assert "shera-dask validate: with / without pseudo-deconvolution (8.3)" in text.err


def test_validate_with_too_few_galaxies_for_the_noise_test_marks_it_not_run(tmp_path, capsys):
    """`validate --galaxies 1`: section 8.5's statistic needs 2 unflagged galaxies; exit 0, not an error."""
    from shera_dask.cli import main

    out = tmp_path / "v"
    rc = main(["validate", "--galaxies", "1", "--tests", "noise", "--noise-realizations", "1", "--no-figures",
               "--out", str(out)])
    text = capsys.readouterr()
    assert rc == 0 and "error" not in text.out and "Traceback" not in text.err, text
    (row,) = [line for line in text.out.splitlines() if line.startswith("sheared COSMOS noise (8.5)")]
    assert row.endswith("not run (too few galaxies)") and re.search(r"only [01] of 1 galaxies", row), row
    assert "not run (too few galaxies)" in (out / "report.md").read_text()


def test_validate_refuses_zero_galaxies(tmp_path, capsys):
    from shera_dask.cli import main

    assert main(["validate", "--galaxies", "0", "--out", str(tmp_path / "v")]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert lines == ["shera-dask validate: error: --galaxies 0: give at least 1 galaxy (or leave it out for all)"]
    assert not (tmp_path / "v").exists()
