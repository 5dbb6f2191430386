"""Input digests: a store records the SHA-256 of every input file, and a resume after any one of them
changed is refused, naming it.

Every kind of input a run can read is used here on copies in a temporary folder: a RealGalaxyCatalog
(the bundled 26-extension sample: its table, its parametric-fits companion, its image file and its PSF
file), a per-galaxy PSF cube, a target PSF stamp and a plugin estimator's module.
"""

from __future__ import annotations

import hashlib
import json
import re
import shutil

import numpy as np
import pytest
from astropy.io import fits

from shera_dask import workflow
from shera_dask.catalog import bundled_path
from shera_dask.config import RunConfig
from shera_dask.errors import ConfigError
from shera_dask.inputs import changed_input, input_digests, input_kinds, register_input_kind
from shera_dask.store import store_attrs
from shera_dask.store_chunks import write_region

from test_lock import tree

CATALOGUE = ("real_galaxy_catalog_26_extension_example.fits", "real_galaxy_catalog_26_extension_example_fits.fits",
             "real_galaxy_images_extension.fits", "real_galaxy_PSF_images_extension.fits")
PLUGIN = "def measure(images, psfs, sky_variance, **options):\n" \
         "    from shera_dask.measurement.example_plugin import measure as example\n" \
         "    return example(images, psfs, sky_variance, **options)\n"


def _gaussian(size, sigma):
    y, x = np.mgrid[:size, :size] - size // 2
    image = np.exp(-0.5 * (x * x + y * y) / sigma ** 2)
    return image / image.sum()


@pytest.fixture
def inputs(tmp_path, monkeypatch):
    folder = tmp_path / "in"
    folder.mkdir()
    for name in CATALOGUE:
        shutil.copy(bundled_path(f"cosmos/{name}"), folder / name)
    fits.PrimaryHDU(np.repeat(_gaussian(25, 1.8)[None], 100, axis=0)).writeto(folder / "psfs.fits")
    fits.PrimaryHDU(_gaussian(25, 1.8)).writeto(folder / "stamp.fits")
    (folder / "my_shapes.py").write_text(PLUGIN)
    monkeypatch.syspath_prepend(str(folder))
    return folder


def _config(folder, out, psf):
    return RunConfig.from_dict({
        "catalog": str(folder / CATALOGUE[0]), "galaxies": 2, "batch_size": 1, "out": str(out),
        "target": {"psf": psf, "stamp_size": 25}, "shears": [[0.02, 0.0], [0.0, -0.02]], "rotations": [0, 90],
        "noise": {"kind": "none"},
        "measurement": {"estimators": ["regauss", {"function": "my_shapes:measure", "kind": "distortion"}]}})


def _changed(path):
    """The same file with one byte of its content changed (a FITS file stays valid: a HISTORY card)."""
    if path.suffix in (".fits", ".psf"):
        with fits.open(path, mode="update") as hdul:
            hdul[0].header["HISTORY"] = "changed"
    else:
        path.write_text(path.read_text() + "# changed\n")


def test_a_resume_after_any_input_file_changed_is_refused_naming_it(inputs, tmp_path, client):
    cube = _config(inputs, tmp_path / "cube.zarr", {"kind": "per_galaxy", "path": str(inputs / "psfs.fits"),
                                                    "scale": 0.2})
    stamp = _config(inputs, tmp_path / "stamp.zarr", {"kind": "stamp", "path": f"{inputs / 'stamp.fits'}:0",
                                                      "scale": 0.2})
    for config in (cube, stamp):
        workflow.run(config, client=client, progress=False)
        write_region(config.out, 1, {"completed": np.zeros(1, bool)})   # its last batch never finished
    recorded = json.loads(store_attrs(cube.out)["input_digests"])
    kinds = {name: entry["kind"] for name, entry in recorded.items()}
    assert kinds == {**{str(inputs / n): "catalogue" for n in CATALOGUE}, str(inputs / "psfs.fits"): "target PSF",
                     str(inputs / "my_shapes.py"): "plugin"}
    for name, entry in recorded.items():   # the digest is the file's SHA-256, written out here
        data = open(name, "rb").read()
        assert entry == {"kind": kinds[name], "bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}
    cases = [(cube, inputs / n) for n in (*CATALOGUE, "psfs.fits", "my_shapes.py")] + [(stamp, inputs / "stamp.fits")]
    for config, path in cases:
        before, backup = tree(config.out), path.read_bytes()
        _changed(path)
        kind = "plugin" if path.suffix == ".py" else "target PSF" if path.name in ("psfs.fits", "stamp.fits") \
            else "catalogue"
        with pytest.raises(ConfigError, match=rf"cannot resume '{re.escape(str(config.out))}': input file "
                                              rf"{re.escape(str(path))} \({kind}\) has changed since the store was "
                                              r"written \(its SHA-256 content digest differs"):
            workflow.run(config, resume=True, client=client, progress=False)
        assert tree(config.out) == before                                 # refused before anything was written
        path.write_bytes(backup)
    for config in (cube, stamp):   # the inputs as they were: resumed
        assert workflow.run(config, resume=True, client=client, progress=False).n_computed == 1


def test_bundled_inputs_are_named_by_their_place_in_the_package():
    from shera_dask.catalog import open_catalog

    config = RunConfig.from_dict({"galaxies": 3, "noise": {"kind": "white", "variance": 1.0, "whiten": True}})
    catalog = open_catalog(config.catalog)
    digests = input_digests(config, catalog, np.arange(3))
    assert "bundled:cosmos/acs_I_unrot_sci_20_cf.fits" in digests                     # the noise correlation
    assert digests["bundled:cosmos/acs_I_unrot_sci_20_cf.fits"]["kind"] == "noise correlation"
    assert all(name.startswith("bundled:") for name in digests)
    assert changed_input(digests, digests) is None
    gone = dict(digests)
    first = next(iter(gone))
    del gone[first]
    assert changed_input(digests, gone) == f"input file {first} (catalogue) is no longer one of the run's inputs"


def test_a_new_kind_of_input_registers_with_one_function(tmp_path):
    from shera_dask.catalog import open_catalog
    from shera_dask import inputs as inputs_module

    model = tmp_path / "model.psf"
    model.write_bytes(b"PSFEx model")
    config = RunConfig.from_dict({"galaxies": 1})
    try:
        register_input_kind("PSF model", lambda config, catalog, rows: [model])
        assert input_kinds()[-1] == "PSF model"
        digests = input_digests(config, open_catalog("bundled"), np.arange(1))
        assert digests[str(model)] == {"kind": "PSF model", "bytes": 11,
                                       "sha256": hashlib.sha256(b"PSFEx model").hexdigest()}
    finally:
        inputs_module._KINDS.pop("PSF model", None)


def test_a_survey_psf_model_file_is_an_input_and_a_changed_one_refuses_the_resume(inputs, tmp_path, client):
    """target.psf of kind psfex (piff takes the same branch of the input kind) records its model file."""
    import os

    model = inputs / "model.psf"
    shutil.copy(os.path.join(os.path.dirname(__file__), "..", "workflows", "psfex_model.psf"), model)
    config = _config(inputs, tmp_path / "psfex.zarr", {"kind": "psfex", "path": str(model), "x": 1000.0,
                                                       "y": 2000.0, "scale": 0.2})
    workflow.run(config, client=client, progress=False)
    write_region(config.out, 1, {"completed": np.zeros(1, bool)})
    recorded = json.loads(store_attrs(config.out)["input_digests"])
    data = model.read_bytes()
    assert recorded[str(model)] == {"kind": "target PSF", "bytes": len(data),
                                    "sha256": hashlib.sha256(data).hexdigest()}
    before = tree(config.out)
    _changed(model)
    with pytest.raises(ConfigError, match=rf"input file {re.escape(str(model))} \(target PSF\) has changed"):
        workflow.run(config, resume=True, client=client, progress=False)
    assert tree(config.out) == before
