"""`shera-dask simulate`: the IDL code's single-galaxy mode, on the bundled SHERA galaxy 147246."""

import numpy as np
import pytest
from astropy.io import fits

import shera_dask
from shera_dask.catalog import bundled_path, read_stamp
from shera_dask.cli import main

STEM = "shera/147246.0_150.416558_1.998697"


def paths():
    return (str(bundled_path(STEM + "_masknoise.fits")), str(bundled_path(STEM + ".psf.fits")),
            str(bundled_path(STEM + ".sdsspsf.fits")))


def test_simulate_writes_the_image_and_records_the_inputs(tmp_path, capsys):
    image, psf, sdss = paths()
    out = tmp_path / "g.fits"
    rc = main(["simulate", "--image", image, "--psf", f"{psf}:0", "--pixel-scale", "0.03",
               "--target-psf", sdss, "--target-psf-bias", "1000", "--target-scale", "0.396",
               "--g1", "0.02", "--g2", "-0.01", "--rotation", "90", "--flux", "1000", "--size", "41",
               "--out", str(out)])
    assert rc == 0 and "wrote" in capsys.readouterr().out
    with fits.open(out) as hdul:
        data, hdr = hdul[0].data, hdul[0].header
    expected = shera_dask.simulate(read_stamp(image), read_stamp(psf), read_stamp(sdss) - 1000.0, pixel_scale=0.03,
                                   target_scale=0.396, shears=[(0.02, -0.01)], rotations=[90.0], flux=1000.0,
                                   size=41)[0, 0]
    assert data.dtype.kind == "f" and data.shape == (41, 41)
    np.testing.assert_array_equal(data, expected)
    assert hdr["G1"] == 0.02 and hdr["G2"] == -0.01 and hdr["ROTATION"] == 90.0
    assert hdr["PIXSCALE"] == 0.03 and hdr["TSCALE"] == 0.396 and hdr["TPSFBIAS"] == 1000.0
    assert hdr["IMAGE"].endswith("_masknoise.fits:0") and hdr["PSEUDODC"] is True
    assert 1.0 < hdr["TPSFFWHM"] < 1.6


def test_simulate_with_an_analytic_target_and_no_pseudo_deconvolution(tmp_path):
    image, psf, _ = paths()
    out = tmp_path / "k.fits"
    assert main(["simulate", "--image", image, "--psf", psf, "--pixel-scale", "0.03", "--target-psf",
                 "kolmogorov:0.8", "--target-scale", "0.2", "--no-pseudo-deconvolve", "--out", str(out)]) == 0
    from shera_dask.psf import KolmogorovPSF

    expected = shera_dask.simulate(read_stamp(image), read_stamp(psf), KolmogorovPSF(0.8, 0.2), pixel_scale=0.03,
                                   target_scale=0.2, pseudo_deconvolve=False)[0, 0]
    with fits.open(out) as hdul:
        assert hdul[0].header["PSEUDODC"] is False and hdul[0].data.shape[0] % 2 == 1
        np.testing.assert_array_equal(hdul[0].data, expected)   # the PSF sheared along, default size
    # and it is not the pseudo-deconvolved image
    deconvolved = shera_dask.simulate(read_stamp(image), read_stamp(psf), KolmogorovPSF(0.8, 0.2), pixel_scale=0.03,
                                      target_scale=0.2, size=expected.shape[0])[0, 0]
    assert np.abs(deconvolved - expected).max() > 1e-3 * np.abs(expected).max()


def test_simulate_with_a_sheared_analytic_target(tmp_path):
    from shera_dask.psf import MoffatPSF

    image, psf, _ = paths()
    out = tmp_path / "m.fits"
    assert main(["simulate", "--image", image, "--psf", psf, "--pixel-scale", "0.03", "--target-psf",
                 "moffat:0.9:beta=3:g1=0.03:g2=-0.02", "--target-scale", "0.2", "--size", "31", "--flux", "100",
                 "--out", str(out)]) == 0
    expected = shera_dask.simulate(read_stamp(image), read_stamp(psf), MoffatPSF(0.9, 0.2, beta=3, g1=0.03, g2=-0.02),
                                   pixel_scale=0.03, target_scale=0.2, flux=100.0, size=31)[0, 0]
    with fits.open(out) as hdul:
        np.testing.assert_array_equal(hdul[0].data, expected)
        assert hdul[0].header["TPSF"] == "moffat:0.9:beta=3:g1=0.03:g2=-0.02"


@pytest.mark.parametrize("change, message", [
    ({"--psf": "PSF:7"}, "HDU"),
    ({"--image": "/nonexistent.fits"}, "nonexistent"),
    ({"--target-scale": "0.02"}, "larger than the input pixel scale"),
    ({"--target-psf": "gaussian:0.05", "--target-scale": "0.04"}, "band limit"),
    ({"--target-psf": "kolmogorov:abc"}, "FWHM"),
    ({"--target-psf": "kolmogorov:0.8:beta=3"}, "unknown or repeated key"),
])
def test_simulate_errors_are_one_line(tmp_path, capsys, change, message):
    image, psf, sdss = paths()
    args = {"--image": image, "--psf": psf, "--pixel-scale": "0.03", "--target-psf": sdss,
            "--target-psf-bias": "1000", "--target-scale": "0.396", "--size": "15", "--out": str(tmp_path / "x.fits")}
    args.update({k: v.replace("PSF", psf) for k, v in change.items()})
    rc = main(["simulate", *[t for kv in args.items() for t in kv]])
    err = capsys.readouterr().err
    assert rc == 2 and message in err and "Traceback" not in err and len(err.strip().splitlines()) == 1


def test_simulate_with_noise_writes_every_realisation(tmp_path):
    image, psf, sdss = paths()
    out = tmp_path / "n.fits"
    common = ["simulate", "--image", image, "--psf", psf, "--pixel-scale", "0.03", "--target-psf", sdss,
              "--target-psf-bias", "1000", "--target-scale", "0.396", "--flux", "1000", "--size", "25"]
    assert main([*common, "--noise", "white", "--noise-variance", "4.0", "--realizations", "3", "--seed", "9",
                 "--out", str(out)]) == 0
    with fits.open(out) as hdul:
        noiseless = hdul["NOISELESS"].data
        noisy = [hdul[0].data, hdul["NOISY1"].data, hdul["NOISY2"].data]
        assert hdul[0].header["NREAL"] == 3 and hdul[0].header["NOISEVAR"] == 4.0
    residuals = np.array([n - noiseless for n in noisy])
    assert not np.allclose(residuals[0], residuals[1])
    assert abs(residuals.var() / 4.0 - 1) < 0.1  # 1875 pixels: 3 sigma is 10%
    again = tmp_path / "again.fits"
    assert main([*common, "--noise", "white", "--noise-variance", "4.0", "--realizations", "3", "--seed", "9",
                 "--out", str(again)]) == 0
    np.testing.assert_array_equal(fits.getdata(again), noisy[0])  # same seed, same noise


def test_simulate_refuses_whitening(tmp_path, capsys):
    image, psf, sdss = paths()
    rc = main(["simulate", "--image", image, "--psf", psf, "--pixel-scale", "0.03", "--target-psf", sdss,
               "--target-psf-bias", "1000", "--target-scale", "0.396", "--noise", "white", "--noise-variance", "1",
               "--whiten", "--out", str(tmp_path / "w.fits")])
    assert rc == 2 and "shera-dask run" in capsys.readouterr().err
    rc = main(["simulate", "--image", image, "--psf", psf, "--pixel-scale", "0.03", "--target-psf", sdss,
               "--target-psf-bias", "1000", "--target-scale", "0.396", "--noise", "white", "--noise-variance", "1",
               "--symmetrize", "4", "--out", str(tmp_path / "s.fits")])
    assert rc == 2 and "shera-dask run" in capsys.readouterr().err


def test_simulate_reports_the_stamp_flux_and_the_conserved_flux(tmp_path, capsys):
    image, psf, sdss = paths()
    out = tmp_path / "f.fits"
    assert main(["simulate", "--image", image, "--psf", psf, "--pixel-scale", "0.03", "--target-psf", sdss,
                 "--target-psf-bias", "1000", "--target-scale", "0.396", "--flux", "1000", "--size", "25",
                 "--out", str(out)]) == 0
    text = capsys.readouterr().out
    with fits.open(out) as hdul:
        data, hdr = hdul[0].data, hdul[0].header
    assert hdr["FLUXGRID"] == 1000.0 and hdr["FLUX"] == pytest.approx(data.sum(), rel=1e-12)
    assert data.sum() < 1000.0  # the wings beyond the 25-pixel stamp
    lost = 1000.0 - data.sum()
    assert (f"flux {data.sum():.6g} in the stamp, of 1000 on the kernel's grid before the stamp is cut from it "
            f"(the conserved total): {lost:.3g} ({lost / 10:.2g}%) lies beyond the stamp's edge (the galaxy's "
            "outskirts and the target PSF's wings)") in text


def test_simulate_says_why_a_stamp_holds_more_than_the_conserved_total(tmp_path, capsys):
    """60 pixels of the SDSS target hold 1000.02 of 1000 (the psField stamp's negative wings beyond
    the edge); the line said "the rest is in the PSF wings beyond its edge", contradicting itself."""
    image, psf, sdss = paths()
    out = tmp_path / "f.fits"
    assert main(["simulate", "--image", image, "--psf", psf, "--pixel-scale", "0.03", "--target-psf", sdss,
                 "--target-psf-bias", "1000", "--target-scale", "0.396", "--g1", "0.02", "--flux", "1000",
                 "--size", "60", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    data = fits.getdata(out)
    gained = data.sum() - 1000.0
    assert gained > 0
    assert (f"flux {data.sum():.6g} in the stamp, of 1000 on the kernel's grid before the stamp is cut from it "
            f"(the conserved total): the stamp holds {gained:.3g} ({gained / 10:.2g}%) more, because what lies "
            "beyond its edge sums negative") in text
    assert "the rest is in the PSF wings" not in text


@pytest.mark.parametrize("size", [24, 25])
def test_simulate_centres_the_input_centre_pixel_on_pixel_size_over_2(tmp_path, size):
    """The documented convention (docs/interfaces.md, simulate): input pixel (N//2, N//2) lands on output
    pixel (size//2, size//2), for odd and even sizes, with a centred (symmetric) target PSF."""
    _, psf, _ = paths()
    y, x = np.indices((201, 201))
    blob = np.exp(-((y - 100) ** 2 + (x - 100) ** 2) / (2 * 12.0 ** 2))
    image = tmp_path / "blob.fits"
    fits.writeto(image, blob)
    out = tmp_path / "c.fits"
    assert main(["simulate", "--image", str(image), "--psf", psf, "--pixel-scale", "0.03", "--target-psf",
                 "gaussian:0.8", "--target-scale", "0.2", "--no-pseudo-deconvolve", "--size", str(size),
                 "--out", str(out)]) == 0
    with fits.open(out) as hdul:
        data, hdr = hdul[0].data, hdul[0].header
    c = size // 2
    window = data[c - 9:c + 10, c - 9:c + 10]   # symmetric about the claimed centre (an even stamp is not)
    yy, xx = np.indices(window.shape) + (c - 9)
    centroid = ((window * yy).sum() / window.sum(), (window * xx).sum() / window.sum())
    assert hdr["CENTER"] == f"{c},{c}"
    np.testing.assert_allclose(centroid, (c, c), atol=1e-6)
    assert np.unravel_index(np.argmax(data), data.shape) == (c, c)


def test_simulate_warns_about_a_pedestal_and_reports_only_a_measured_fwhm(tmp_path, capsys):
    image, psf, sdss = paths()
    common = ["simulate", "--image", image, "--psf", psf, "--pixel-scale", "0.03", "--target-scale", "0.396",
              "--size", "25"]
    assert main([*common, "--target-psf", sdss, "--out", str(tmp_path / "a.fits")]) == 0  # no --target-psf-bias
    err = capsys.readouterr().err
    assert "pedestal of 1000 counts" in err and "--target-psf-bias" in err and "Warning" not in err
    assert main([*common, "--target-psf", sdss, "--target-psf-bias", "1000", "--out", str(tmp_path / "b.fits")]) == 0
    assert "pedestal" not in capsys.readouterr().err
    sharp = np.zeros((25, 25))
    sharp[12, 12] = 1.0
    fits.writeto(tmp_path / "sharp.fits", sharp)
    assert main([*common, "--target-psf", str(tmp_path / "sharp.fits"), "--band-limit", "ignore",
                 "--out", str(tmp_path / "c.fits")]) == 0
    assert "target PSF FWHM not measured" in capsys.readouterr().out
    assert "TPSFFWHM" not in fits.getheader(tmp_path / "c.fits")
    assert 1.0 < fits.getheader(tmp_path / "b.fits")["TPSFFWHM"] < 1.6


def test_simulate_records_long_paths_whole_and_quietly(tmp_path, capsys):
    import shutil

    image, psf, sdss = paths()
    deep = tmp_path / ("a_rather_long_folder_name_" * 3)
    deep.mkdir()
    long_sdss = shutil.copy(sdss, deep / "target_psf_of_the_sdss_field.fits")
    out = tmp_path / "l.fits"
    assert main(["simulate", "--image", image, "--psf", psf, "--pixel-scale", "0.03", "--target-psf", str(long_sdss),
                 "--target-psf-bias", "1000", "--target-scale", "0.396", "--size", "15", "--out", str(out)]) == 0
    assert "Card is too long" not in capsys.readouterr().err
    assert fits.getheader(out)["TPSF"] == str(long_sdss)
