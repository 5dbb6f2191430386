"""The public interface: measure / measure_arrays arguments, centroid, per-image PSFs, Dataset."""

import numpy as np
import pytest

from shera_dask import measure
from shera_dask.errors import InputError
from shera_dask.measurement import FLAGS, measure_arrays, result_keys
from extras import require

galsim = require("galsim")


def _images():
    psf = galsim.Gaussian(sigma=1.6)
    gals = [galsim.Gaussian(sigma=s).shear(e1=e, e2=-e / 2) for s, e in ((2.5, 0.2), (3.0, -0.1), (2.0, 0.3))]
    imgs = np.array([galsim.Convolve(g, psf).drawImage(nx=40, ny=40, scale=1.0).array for g in gals])
    return imgs.reshape(3, 1, 40, 40), psf.drawImage(nx=40, ny=40, scale=1.0).array


@pytest.mark.parametrize("estimator", ["regauss", "ksb", "bj", "linear"])
def test_dataset_matches_arrays_and_documents_itself(estimator):
    imgs, psf = _images()
    ds = measure(imgs, psf, sky_variance=0.5, estimator=estimator)
    arr = measure_arrays(imgs, psf, sky_variance=0.5, estimator=estimator)
    assert list(ds.data_vars) == list(result_keys(estimator))
    for k in result_keys(estimator):
        assert ds[k].dims == ("image_0", "image_1")
        np.testing.assert_array_equal(ds[k].values, arr[k])
        assert "units" in ds[k].attrs and ds[k].attrs["description"]
    assert ds.attrs["estimator"] == estimator
    assert ds.attrs["estimator_kind"] == ("shear" if estimator == "ksb" else "distortion")
    assert ds.attrs["flag_CORRECTION_FAILED"] == FLAGS["CORRECTION_FAILED"]


def test_per_image_psfs_equal_shared_psf_and_centroid_broadcasts():
    imgs, psf = _images()
    shared = measure_arrays(imgs, psf, estimator="ksb")
    per = measure_arrays(imgs, np.broadcast_to(psf, imgs.shape), estimator="ksb")
    for k in result_keys("ksb"):
        np.testing.assert_allclose(per[k], shared[k], rtol=1e-13, atol=1e-15, err_msg=k)
    # the default guess is the stamp centre; a scalar pair and per-image arrays broadcast
    c = measure_arrays(imgs, psf, centroid=(19.5, 19.5))
    np.testing.assert_array_equal(c["e1_corr"], measure_arrays(imgs, psf)["e1_corr"])
    c2 = measure_arrays(imgs, psf, centroid=(np.full((3, 1), 19.0), 20.0))
    np.testing.assert_allclose(c2["e1_corr"], c["e1_corr"], atol=3e-6)
    with pytest.raises(InputError, match="centroid"):
        measure_arrays(imgs, psf, centroid=(np.zeros(4), 1.0))
    with pytest.raises(InputError, match="centroid"):
        measure_arrays(imgs, psf, centroid=5.0)
    with pytest.raises(InputError, match="unknown estimator"):
        measure_arrays(imgs, psf, estimator="hsm")
