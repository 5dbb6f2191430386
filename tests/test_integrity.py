"""Checksummed chunks and chunk records: a damaged store is an error naming the damage, never data.

One small finished run (6 bundled galaxies, noise, 3 batches, estimators REGAUSS and KSB) is copied
and damaged per test; `shera-dask check`, `fit`, `plot` and `measure` must each exit 2 with one line
naming the damaged array and batch, and `run --resume` must repair the copy to the very bytes of the
original.
"""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from shera_dask import workflow
from shera_dask.cli import main
from shera_dask.config import RunConfig
from shera_dask.integrity import verify_store
from shera_dask.store_chunks import chunk_key

from test_lock import tree

CONFIG = {"galaxies": 6, "target": {"psf": {"kind": "kolmogorov", "fwhm": 0.8, "scale": 0.2}, "stamp_size": 25},
          "shears": [[0.02, 0.0], [0.0, -0.02]], "rotations": [0, 90],
          "noise": {"kind": "white", "variance": 0.5, "realizations": 1}, "batch_size": 2,
          "measurement": {"estimators": ["regauss", "ksb"]}}
FIT = ["--r2-min", "0", "--bootstrap", "5"]


@pytest.fixture(scope="module")
def finished(tmp_path_factory, client):
    path = tmp_path_factory.mktemp("integrity") / "run.zarr"
    workflow.run(RunConfig.from_dict({**CONFIG, "out": str(path)}), client=client, progress=False)
    return path


def _copy(finished, tmp_path):
    out = tmp_path / "x.zarr"
    shutil.copytree(finished, out)
    return out


def _chunk(store, name, batch):
    ndim = len(json.loads((store / name / "zarr.json").read_text())["shape"])
    return store / chunk_key(name, batch, ndim)


def _damage(store, name, batch, how):
    file = _chunk(store, name, batch)
    if how == "deleted":
        file.unlink()
    elif how == "truncated":
        data = file.read_bytes()
        file.write_bytes(data[:len(data) // 2])
    else:  # one bit flipped, same size
        data = bytearray(file.read_bytes())
        data[len(data) // 3] ^= 0x10
        file.write_bytes(bytes(data))


def _one_error(capsys, rc):
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert rc == 2 and len(lines) == 1 and "Traceback" not in captured.err, captured.err
    return lines[0]


#: a deleted and a truncated chunk in an image array and in a measurement array (top level and group)
DAMAGE = [("noiseless", 0, "deleted", "missing"), ("noisy", 1, "truncated", "truncated"),
          ("e1_corr", 2, "deleted", "missing"), ("measurements/regauss/R2", 1, "truncated", "truncated")]


@pytest.mark.parametrize("name, batch, how, problem", DAMAGE, ids=[f"{d[0]}-{d[2]}" for d in DAMAGE])
def test_damage_is_named_by_every_reader_and_resume_repairs_it(finished, tmp_path, capsys, client, name, batch,
                                                               how, problem):
    store = _copy(finished, tmp_path)
    original = tree(store)
    _damage(store, name, batch, how)
    damaged = tree(store)
    galaxies = f"galaxies {2 * batch}-{2 * batch + 1}"
    expect = f"{store} is damaged: {name} batch {batch} ({galaxies}): {problem}; repair it with " \
             f"`shera-dask run --out {store} --resume`"
    assert _one_error(capsys, main(["check", str(store)])) == f"shera-dask check: error: {expect}"
    assert _one_error(capsys, main(["fit", str(store), *FIT])) == f"shera-dask fit: error: {expect}"
    assert _one_error(capsys, main(["plot", str(store), "--out", str(tmp_path / "figs"), "--bootstrap", "5"])) \
        == f"shera-dask plot: error: {expect}"
    assert _one_error(capsys, main(["measure", str(store), "--estimator", "bj", "--cluster",
                                    client.scheduler.address, "--quiet"])) == f"shera-dask measure: error: {expect}"
    assert tree(store) == damaged and not (tmp_path / "figs").exists()        # none of them wrote anything
    assert main(["run", "--out", str(store), "--resume", "--cluster", client.scheduler.address, "--quiet"]) == 0
    assert capsys.readouterr().out.startswith("shera-dask run: 6 galaxies x 8 images")
    assert tree(store) == original                                            # repaired, byte for byte
    assert main(["check", str(store)]) == 0
    assert capsys.readouterr().out.strip() == (f"{store}: intact: {verify_store(store).chunks} chunks in 3 batch(es) "
                                               f"match their checksums and chunk records "
                                               f"({verify_store(store).bytes / 1e6:.1f} MB read)")


def test_every_damage_in_one_line_and_what_each_reader_verifies(finished, tmp_path, capsys):
    store = _copy(finished, tmp_path)
    for name, batch, how, _ in DAMAGE:
        _damage(store, name, batch, how)
    line = _one_error(capsys, main(["check", str(store)]))
    assert line == (f"shera-dask check: error: {store} is damaged: noiseless batch 0 (galaxies 0-1): missing; "
                    "noisy batch 1 (galaxies 2-3): truncated; e1_corr batch 2 (galaxies 4-5): missing; "
                    "measurements/regauss/R2 batch 1 (galaxies 2-3): truncated; "
                    f"repair it with `shera-dask run --out {store} --resume`")
    # a flipped bit keeps the size: only a reader of the content sees it; fit reads the measurements, not the images
    store = _copy(finished, tmp_path / "flip")
    _damage(store, "noisy", 0, "flipped")
    assert "noisy batch 0 (galaxies 0-1): checksum mismatch" in _one_error(capsys, main(["check", str(store)]))
    assert main(["fit", str(store), *FIT, "--no-save"]) == 0
    capsys.readouterr()
    _damage(store, "measurements/ksb/e1", 2, "flipped")
    line = _one_error(capsys, main(["fit", str(store), *FIT, "--no-save"]))
    assert "measurements/ksb/e1 batch 2 (galaxies 4-5): checksum mismatch" in line and "noisy" not in line
    # without the records a deleted chunk would read as NaN: the zarr read is silent about it
    import xarray as xr

    _damage(store, "e1", 1, "deleted")
    assert np.isnan(xr.open_zarr(store).e1.values[2:4]).all()
    assert "e1 batch 1 (galaxies 2-3): missing" in verify_store(store, deep=False).line()


def test_damaged_records_and_completion_flags_are_damage_too(finished, tmp_path, capsys, client):
    store = _copy(finished, tmp_path)
    original = tree(store)
    _damage(store, "chunk_records/chunks", 1, "truncated")
    _damage(store, "measurements/ksb/completed", 2, "flipped")
    _damage(store, "galaxy", 0, "truncated")                          # a coordinate, written at creation
    line = _one_error(capsys, main(["check", str(store)]))
    assert line == (f"shera-dask check: error: {store} is damaged: galaxy (written at creation): truncated; "
                    "chunk_records batch 1 (galaxies 2-3): truncated; measurements/ksb/completed batch 2 "
                    f"(galaxies 4-5): checksum mismatch; repair it with `shera-dask run --out {store} --resume`")
    assert main(["run", "--out", str(store), "--resume", "--cluster", client.scheduler.address, "--quiet"]) == 0
    capsys.readouterr()
    assert tree(store) == original


def test_a_group_written_by_measure_is_repaired_by_measure(finished, tmp_path, capsys, client):
    store = _copy(finished, tmp_path)
    plugin = "shera_dask.measurement.example_plugin:measure"
    assert main(["measure", str(store), "--estimator", plugin, "--option", "sigma=2.5", "--cluster",
                 client.scheduler.address, "--quiet"]) == 0
    capsys.readouterr()
    measured = tree(store)
    _damage(store, "measurements/measure/e1_corr_noisy", 0, "deleted")
    line = _one_error(capsys, main(["fit", str(store), "--estimator", "measure", *FIT]))
    repair = (f"shera-dask measure {store} --estimator {plugin} --name measure --kind distortion "
              "--option sigma=2.5")
    assert line.endswith(f"measurements/measure/e1_corr_noisy batch 0 (galaxies 0-1): missing; repair it with `{repair}`")
    # `run --resume` leaves that group to `measure` (nothing of the run's is damaged)
    assert main(["run", "--out", str(store), "--resume", "--cluster", client.scheduler.address, "--quiet"]) == 0
    assert main(["measure", *repair.split()[2:], "--cluster", client.scheduler.address, "--quiet"]) == 0
    capsys.readouterr()
    assert tree(store) == measured


def test_a_store_without_checksums_stays_readable(tmp_path, capsys, client, monkeypatch):
    """Layout 1 (before checksums and records; made here with the codecs of then): fit reads it, check says
    what it cannot tell, and a chunk that does not decode is still found."""
    from zarr.codecs import BloscCodec, ZstdCodec

    from shera_dask import store as store_module, store_chunks

    def then(name, batch_names):
        if name in ("noiseless", "target_psf"):
            return [BloscCodec(cname="lz4", clevel=5, shuffle="shuffle")]
        return [] if name in batch_names else [ZstdCodec()]

    monkeypatch.setattr(store_module, "_compressors", then)
    monkeypatch.setattr(store_chunks, "create_chunk_records", lambda *args, **kwargs: None)
    monkeypatch.setattr(store_module, "LAYOUT_VERSION", 1)
    out = tmp_path / "old.zarr"
    workflow.run(RunConfig.from_dict({**CONFIG, "out": str(out)}), client=client, progress=False)
    monkeypatch.undo()
    codecs = json.loads((out / "e1" / "zarr.json").read_text())["codecs"]
    assert [c["name"] for c in codecs] == ["bytes"] and not (out / "chunk_records").exists()
    assert main(["fit", str(out), *FIT, "--no-save"]) == 0
    capsys.readouterr()
    assert main(["check", str(out)]) == 0
    assert capsys.readouterr().out.strip() == (f"{out}: every chunk decodes (layout 1: written before checksums and "
                                               "chunk records, so a deleted chunk cannot be told from an empty one)")
    _damage(out, "noisy", 1, "truncated")
    assert "noisy batch 1 (galaxies 2-3): unreadable" in _one_error(capsys, main(["check", str(out)]))
    with pytest.raises(Exception, match="store layout 1, this one writes 2"):  # not resumed with checksums
        workflow.run(RunConfig.from_dict({**CONFIG, "out": str(out)}), resume=True, client=client, progress=False)
