"""Stamp checks: validation, PSF normalisation, the paper's size rule, the edge-flux flag."""

import numpy as np
import pytest

from shera_dask import stamps
from shera_dask.errors import InputError

from analytic import gaussian_stamp


def test_validate_image_reports_position_of_bad_pixels():
    arr = np.ones((4, 5))
    arr[2, 3] = np.nan
    with pytest.raises(InputError, match=r"1 non-finite .* \[2, 3\]"):
        stamps.validate_image(arr, "galaxy 7")
    with pytest.raises(InputError, match="2-D"):
        stamps.validate_image(np.ones(5))
    with pytest.raises(InputError, match="empty"):
        stamps.validate_image(np.ones((0, 3)))
    assert stamps.validate_image(np.ones((2, 2), np.int16)).dtype == np.float64


def test_normalised_psf():
    psf, total = stamps.normalised_psf(np.full((3, 3), 2.0))
    assert total == 18.0 and psf.sum() == pytest.approx(1.0)
    with pytest.raises(InputError, match="pixel sum is 0"):
        stamps.normalised_psf(np.zeros((3, 3)))


def test_half_light_radius_is_robust_to_noise():
    sigma = 4.0  # pixels
    clean = gaussian_stamp(201, 1.0, sigma**2 * np.eye(2), flux=100.0)
    noisy = clean + np.random.default_rng(0).normal(0, 1e-3, clean.shape)
    expected = sigma * np.sqrt(2 * np.log(2))
    assert stamps.half_light_radius(clean) == pytest.approx(expected, rel=1e-3)
    assert stamps.half_light_radius(noisy) == pytest.approx(expected, rel=0.02)


def test_stamp_size_follows_the_paper_rule():
    # the paper: L = 11 sqrt((1.5 r_half)^2 + (1.2 / (0.03 * 2.35))^2) COSMOS pixels
    r_half = 10.0
    length = 11 * np.hypot(1.5 * r_half, 1.2 / (0.03 * 2.35))
    assert stamps.ideal_stamp_length(r_half, 1.2, 0.03) == pytest.approx(length)
    n = stamps.stamp_size(r_half, 1.2, 0.03, 0.396)
    assert n % 2 == 1 and n >= length * 0.03 / 0.396 and n - 2 < length * 0.03 / 0.396
    assert stamps.stamp_size(0.0, 0.1, 0.03, 0.396) == stamps.MIN_STAMP_SIZE


def test_edge_flux_ratio_flags_light_at_the_border():
    centred = gaussian_stamp(21, 1.0, 2.0**2 * np.eye(2))
    shifted = gaussian_stamp(21, 1.0, 4.0**2 * np.eye(2), centre=(7.0, 0.0))
    ratios = stamps.edge_flux_ratio(np.stack([centred, shifted]))
    assert ratios[0] < 1e-5 < stamps.EDGE_FLUX_LIMIT < ratios[1]
    assert stamps.edge_flux_ratio(np.zeros((5, 5))) == np.inf


def test_fwhm_from_moments_reaches_the_fixed_point_of_the_weighted_moment():
    """The secant steps converge to where the plain iteration sigma_w^2 <- m(sigma_w^2) converges."""
    from shera_dask.catalog import open_catalog

    def plain(image, iterations=400):
        ys, xs = np.indices(image.shape)
        x0, y0 = stamps.centroid(image)
        r2 = (xs - x0) ** 2 + (ys - y0) ** 2
        w2 = 4.0
        for _ in range(iterations):
            w = np.exp(-0.5 * r2 / w2)
            w2 = (w * r2 * image).sum() / (w * image).sum()
        return stamps.FWHM_PER_SIGMA * np.sqrt(w2)

    cat = open_catalog("cosmos26")
    for i in (0, 5, 33, 71):
        gal = cat.galaxy(i)
        for image in (gal.image, gal.psf):
            assert stamps.fwhm_from_moments(image) == pytest.approx(plain(image), rel=1e-11)
