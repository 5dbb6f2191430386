"""Zarr store: layout up front, one writer per chunk, completion records, output-path rules."""

from __future__ import annotations

import numpy as np
import pytest
import xarray as xr

from shera_dask.errors import DataError
from shera_dask.store import (MEASUREMENT_KEYS, StoreLayout, completed_mask, create_store, finalize,
                              is_store, open_results)
from shera_dask.store_chunks import write_region


def _layout(n=7, batch=3, nr=2):
    return StoreLayout(ids=np.arange(n, dtype=np.int64) * 10 + 5,
                       shears=np.array([[0.02, 0.0], [0.0, -0.02], [0.01, 0.01]]),
                       rotations=np.array([0.0, 90.0]), realizations=nr, stamp_size=9, batch_size=batch,
                       catalog={"mag": np.linspace(20, 24, n), "weight": np.ones(n)},
                       catalog_index=np.arange(n)[::-1].copy())


def test_layout_dims_coords_and_chunks(tmp_path):
    path = tmp_path / "s.zarr"
    layout = _layout()
    create_store(path, layout, {"seed": 3, "config": "{}"})
    ds = xr.open_zarr(path, consolidated=False)
    assert dict(ds.sizes) == {"galaxy": 7, "shear": 3, "rotation": 2, "realization": 2, "y": 9, "x": 9,
                              "psf_y": 9, "psf_x": 9, "wcs_i": 2, "wcs_j": 2}
    assert ds.target_psf.dims == ("galaxy", "psf_y", "psf_x") and ds.target_psf.dtype == np.float64
    assert ds.wcs_jacobian.dims == ("galaxy", "wcs_i", "wcs_j") and ds.wcs_jacobian.dtype == np.float64
    assert "position_x" not in ds  # only where a PSF model is evaluated at positions
    assert all(ds[name].dims == ("galaxy",) for name in ("psf_fwhm", "psf_e1", "psf_e2", "psf_sigma", "sky_variance"))
    assert ds.noiseless.dims == ("galaxy", "shear", "rotation", "y", "x")
    assert ds.noisy.dims == ("galaxy", "shear", "rotation", "realization", "y", "x")
    assert ds.noiseless.dtype == np.float32 and ds.noisy.dtype == np.float32
    for key in MEASUREMENT_KEYS:
        assert ds[key].dims == ("galaxy", "shear", "rotation")
        assert ds[f"{key}_noisy"].dims == ("galaxy", "shear", "rotation", "realization")
    assert ds.flag.dtype == np.uint32 and ds.e1.dtype == np.float64
    # one chunk per batch along galaxy, whole along every other axis
    assert ds.noisy.encoding["chunks"] == (3, 3, 2, 2, 9, 9)
    assert ds.e1.encoding["chunks"] == (3, 3, 2)
    np.testing.assert_array_equal(ds.galaxy, layout.ids)
    np.testing.assert_array_equal(ds.g1, [0.02, 0.0, 0.01])
    np.testing.assert_array_equal(ds.g2, [0.0, -0.02, 0.01])
    assert {"g1", "g2", "catalog_index"} <= set(ds.coords)
    np.testing.assert_array_equal(ds.mag, layout.catalog["mag"])     # catalogue columns up front
    assert np.isnan(ds.noise_variance).all()                          # absent column -> NaN
    assert np.isnan(ds.e1).all() and not ds.completed.any()          # nothing written yet
    assert ds.attrs["seed"] == 3 and is_store(path)
    # noiseless stamps: Blosc-LZ4 with byte shuffle; noisy stamps (incompressible) raw; each chunk checksummed
    import zarr

    group = zarr.open_group(str(path), mode="r")
    assert [type(c).__name__ for c in group["noiseless"].compressors] == ["BloscCodec", "Crc32cCodec"]
    assert group["noiseless"].compressors[0].shuffle.value == "shuffle"
    assert [type(c).__name__ for c in group["noisy"].compressors] == ["Crc32cCodec"]
    arrays = [name for name in ds.variables] + ["chunk_records/chunks"]
    assert all(type(group[name].compressors[-1]).__name__ == "Crc32cCodec" for name in arrays)


def test_region_writes_touch_only_their_chunk(tmp_path):
    path = tmp_path / "s.zarr"
    layout = _layout()
    create_store(path, layout)
    assert layout.batches() == [(0, 3), (3, 6), (6, 7)]
    rng = np.random.default_rng(1)
    img = rng.normal(size=(3, 3, 2, 9, 9)).astype(np.float32)
    e1 = rng.normal(size=(3, 3, 2))
    write_region(path, 3, {"noiseless": img, "e1": e1, "flag": np.full((3, 3, 2), 5, np.uint32),
                           "completed": np.ones(3, bool)})
    chunk_dirs = sorted(p.name for p in (path / "noiseless" / "c").iterdir())
    assert chunk_dirs == ["1"]  # only batch 1's chunk exists on disk
    np.testing.assert_array_equal(completed_mask(path), [0, 0, 0, 1, 1, 1, 0])
    finalize(path)
    ds = open_results(path)
    np.testing.assert_array_equal(ds.noiseless[3:6].values, img)
    np.testing.assert_array_equal(ds.e1[3:6].values, e1)
    assert np.isnan(ds.e1[:3]).all() and (ds.flag[3:6] == 5).all()
    with pytest.raises(DataError, match="does not fit"):
        write_region(path, 0, {"e1": np.zeros((3, 4, 2))})


def test_no_noise_no_noisy_arrays(tmp_path):
    create_store(tmp_path / "s.zarr", _layout(nr=0))
    ds = xr.open_zarr(tmp_path / "s.zarr", consolidated=False)
    assert "noisy" not in ds and "e1_noisy" not in ds and "realization" not in ds.dims


def test_store_opens_quietly_at_every_stage(tmp_path):
    import warnings

    def open_as_the_readme_shows():
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # xarray's consolidated-metadata RuntimeWarning would raise
            return xr.open_zarr(str(path))

    path = tmp_path / "s.zarr"
    create_store(path, _layout())
    assert open_as_the_readme_shows().completed.sum() == 0                  # just created
    write_region(path, 3, {"e1": np.ones((3, 3, 2)), "completed": np.ones(3, bool)})
    ds = open_as_the_readme_shows()                                         # interrupted
    assert (ds.e1[3:6] == 1).all() and ds.completed.sum() == 3
    finalize(path)
    assert open_as_the_readme_shows().completed.sum() == 3                  # finished


def test_clear_calibration_removes_the_fit_groups(tmp_path):
    import warnings

    from shera_dask.store import clear_calibration

    path = tmp_path / "s.zarr"
    create_store(path, _layout())
    assert clear_calibration(path) == []
    fit = xr.Dataset({"m1": ((), 0.1)})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        fit.to_zarr(str(path), group="calibration/noiseless", mode="w", consolidated=False)
    assert clear_calibration(path) == ["calibration/noiseless"]
    assert not (path / "calibration").exists()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        xr.open_zarr(str(path))


def test_open_results_refuses_other_things(tmp_path):
    with pytest.raises(DataError, match="not a shera-dask"):
        open_results(tmp_path)


def test_direct_chunk_writes_equal_zarr_writes(tmp_path, monkeypatch):
    """Raw arrays are written as chunk files without zarr: the same bytes on disk, edge chunk included."""
    import zarr

    from shera_dask import store as store_mod, store_chunks

    layout = _layout(n=7, batch=3)
    rng = np.random.default_rng(4)
    batch = {name: (rng.normal(size=(1,) + _shape_of(layout, dims)[1:]) * 10).astype(dtype)
             for name, (dims, dtype) in store_mod.batch_variables(layout).items()}
    batch["completed"] = np.ones(1, bool)
    direct, via_zarr = tmp_path / "direct.zarr", tmp_path / "zarr.zarr"
    create_store(direct, layout)
    create_store(via_zarr, layout)
    calls = []
    real = store_chunks._write_raw_chunk
    monkeypatch.setattr(store_chunks, "_write_raw_chunk", lambda *a: calls.append(a[1]) or real(*a))
    write_region(direct, 6, batch)  # the last, partial chunk (galaxy 6 of 0..6)
    assert "noiseless" not in calls and {"e1", "noisy", "flag", "completed"} <= set(calls)
    monkeypatch.setattr(store_chunks, "raw_chunk_layout", lambda path, name: None)
    write_region(via_zarr, 6, batch)
    for name in batch:
        a = zarr.open_group(str(direct), mode="r")[name]
        b = zarr.open_group(str(via_zarr), mode="r")[name]
        np.testing.assert_array_equal(a[:], b[:], err_msg=name)
        np.testing.assert_array_equal(a[6:], batch[name], err_msg=name)
        chunk = "c/2" + "/0" * (len(a.shape) - 1)
        if name != "noiseless":
            assert (direct / name / chunk).read_bytes() == (via_zarr / name / chunk).read_bytes(), name
    np.testing.assert_array_equal(completed_mask(direct), [0, 0, 0, 0, 0, 0, 1])


def _shape_of(layout, dims):
    sizes = {"galaxy": layout.n_galaxies, "shear": len(layout.shears), "rotation": len(layout.rotations),
             "realization": layout.realizations, "y": layout.stamp_size, "x": layout.stamp_size,
             "psf_y": layout.stamp_size, "psf_x": layout.stamp_size, "wcs_i": 2, "wcs_j": 2}
    return tuple(sizes[d] for d in dims)


def test_every_store_variable_says_what_it_is(tmp_path):
    """CF-style long_name, units and description on every data variable, root and estimator groups;
    a _noisy twin says it is of the noisy realisations, and a group's weight is the estimator's."""
    from shera_dask.store import create_measurement_group, open_measurement_group

    path = tmp_path / "s.zarr"
    layout = _layout()
    create_store(path, layout, {"seed": 3, "config": "{}"})
    create_measurement_group(path, layout, "plug", ("e1_corr", "e2_corr", "flag", "weight", "sigma_e", "R2"))
    ds = xr.open_zarr(path, consolidated=False)
    grp = open_measurement_group(path, "plug")
    for data in (ds, grp):
        for name, var in data.data_vars.items():
            attrs = var.attrs
            assert {"long_name", "units", "description"} <= set(attrs), name
            assert all(isinstance(attrs[k], str) and attrs[k] for k in ("long_name", "units", "description")), name
    assert ds["e1"].attrs["long_name"] == "observed distortion e1"
    assert ds["e1_corr_noisy"].attrs["long_name"] == "PSF-corrected e1 (noisy)"
    assert ds["e1_corr_noisy"].attrs["description"].endswith("of each noisy realisation")
    assert ds["noisy"].attrs["long_name"] == "noisy image" and ds["noisy"].attrs["units"] == "count"
    assert ds["psf_fwhm"].attrs["units"] == "arcsec" and ds["Mxx"].attrs["units"] == "pixel2"
    assert ds["weight"].attrs["long_name"] == "catalogue weight"
    assert grp["weight"].attrs["long_name"] == "estimator weight"
    assert "2 x GalSim corrected_shape_err" in grp["sigma_e"].attrs["description"]


@pytest.mark.parametrize("kind, estimate", [("distortion", "e1_corr"), ("shear", "g1_corr")])
def test_a_group_written_before_revision_5_reads_in_todays_names(tmp_path, kind, estimate):
    """Old groups stored the estimate as e1, e2 and the observed distortions as e1_observed, e2_observed:
    open_measurement_group renames them (the store's arrays stay as they are); a current group is untouched."""
    import zarr

    from shera_dask.store import create_measurement_group, open_measurement_group

    path = tmp_path / "s.zarr"
    layout = _layout()
    create_store(path, layout, {"seed": 3, "config": "{}"})
    create_measurement_group(path, layout, "old", ("e1", "e2", "flag", "e1_observed", "e2_observed", "R2"),
                             {"kind": kind})
    zarr.open_group(str(path), path="measurements/old", mode="r+")["e1"][:] = 0.25
    zarr.open_group(str(path), path="measurements/old", mode="r+")["e1_observed"][:] = 0.5
    grp = open_measurement_group(path, "old")
    c1, c2 = estimate, estimate.replace("1", "2")
    assert {c1, c2, "e1", "e2", f"{c1}_noisy", "e1_noisy"} <= set(grp.data_vars)
    assert not {"e1_observed", "e2_observed", "e1_observed_noisy"} & set(grp.data_vars)
    assert (grp[c1].values == 0.25).all() and (grp["e1"].values == 0.5).all()
    assert "e1_observed" in zarr.open_group(str(path), path="measurements/old", mode="r")   # store unchanged
    create_measurement_group(path, layout, "new", (c1, c2, "flag", "e1", "e2"), {"kind": kind})
    assert set(open_measurement_group(path, "new").data_vars) == set(
        xr.open_zarr(path, group="measurements/new", consolidated=False).data_vars)
