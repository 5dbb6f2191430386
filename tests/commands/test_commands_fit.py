"""`shera-dask fit` / `plot` on finished and unfinished stores; a resumed run drops stale fits.

One small noiseless run (8 bundled galaxies, 3 shears x 2 rotations, batches of 4) on an
in-process Dask client; "unfinished" is made by clearing the `completed` record of its last batch,
which is what an interrupted run leaves.
"""

from __future__ import annotations

import json
import re
import shutil

import numpy as np
import pytest

from shera_dask import workflow
from shera_dask.cli import main
from shera_dask.config import RunConfig
from shera_dask.store import completed_mask
from shera_dask.store_chunks import write_region

CONFIG = {"galaxies": 8, "target": {"psf": {"kind": "kolmogorov", "fwhm": 0.8, "scale": 0.2}, "stamp_size": 41},
          "shears": [[0.02, 0.0], [0.0, -0.02], [-0.01, 0.01]], "rotations": [0, 90], "noise": {"kind": "none"},
          "batch_size": 4}
FIT = ["--r2-min", "0", "--bootstrap", "20"]  # 7 of the 8 galaxies pass these cuts


@pytest.fixture(scope="module")
def finished(tmp_path_factory, client):
    path = tmp_path_factory.mktemp("fit") / "run.zarr"
    workflow.run(RunConfig.from_dict({**CONFIG, "out": str(path)}), client=client, progress=False)
    return path


def _unfinished(finished, tmp_path):
    path = tmp_path / "cut.zarr"
    shutil.copytree(finished, path)
    write_region(path, 4, {"completed": np.zeros(4, bool)})  # the last batch never finished
    return path


@pytest.mark.parametrize("command", [["fit", *FIT], ["plot", "--bootstrap", "5"]])
def test_unfinished_store_is_refused_with_the_fraction_and_resume(finished, tmp_path, capsys, command):
    path = _unfinished(finished, tmp_path)
    out = tmp_path / "figs"
    rc = main([command[0], str(path), *command[1:], *(["--out", str(out)] if command[0] == "plot" else [])])
    err = capsys.readouterr().err
    assert rc == 2 and len(err.strip().splitlines()) == 1, err
    assert err.startswith(f"shera-dask {command[0]}: error:")
    assert "4 of 8 galaxies" in err and "50%" in err and "--resume" in err and "--partial" in err
    assert not (path / "calibration").exists() and not out.exists()


def test_partial_fit_says_so_and_a_resume_clears_it(finished, tmp_path, capsys, client):
    path = _unfinished(finished, tmp_path)
    assert main(["fit", str(path), *FIT, "--json", "--partial"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["partial"] == "4 of 8 galaxies" and d["n_galaxies"] <= 4
    assert main(["fit", str(path), *FIT, "--partial"]) == 0
    assert capsys.readouterr().out.startswith("PARTIAL: an unfinished run, fitted on the 4 of 8 galaxies")
    assert (path / "calibration" / "noiseless").is_dir()
    # the resumed run changes the measurements: the partial fit must not survive it
    config = json.loads(json.loads((path / "zarr.json").read_text())["attributes"]["config"])
    workflow.run(RunConfig.from_dict({**config, "out": str(path)}), resume=True, client=client, progress=False)
    assert completed_mask(path).all() and not (path / "calibration").exists()
    assert main(["fit", str(path), *FIT, "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert "partial" not in d and d["n_galaxies"] == 7


def test_finished_store_fits_without_partial(finished, capsys):
    assert main(["fit", str(finished), *FIT, "--json", "--no-save"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert "partial" not in d and d["n_galaxies"] == 7


def test_fit_prints_each_cut_in_words_and_says_when_the_sample_is_too_small(finished, capsys):
    assert main(["fit", str(finished), *FIT, "--no-save"]) == 0
    text = capsys.readouterr().out
    selection = next(line for line in text.splitlines() if line.startswith("selection: "))
    assert selection.startswith("selection: 8 galaxies with shapes; 7 without a galaxy flag; ")
    assert selection.endswith("; 7 resolution R2 > 0; 7 |e| < 2")
    assert "Cuts(" not in text and "r2_min=" not in text
    assert not re.search(r"\bE:[a-z]", text) and "(paper section 9)" in text   # words, not LaTeX labels
    assert "NOTE: 7 galaxies is too small a sample to be a calibration statement" in text
    assert "`galsim_download_cosmos -s 25.2`" in text and "README: A real calibration" in text   # the route
    assert main(["fit", str(finished), *FIT, "--no-save", "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["cut_counts"][0] == ["with shapes", 8] and d["cut_counts"][-1][1] == d["n_galaxies"] == 7


def test_run_summary_counts_the_cuts(finished, client, tmp_path):
    config = {**CONFIG, "out": str(tmp_path / "s.zarr")}
    text = str(workflow.run(RunConfig.from_dict(config), client=client, progress=False))
    assert "Cuts(" not in text and "0.3333333333333333" not in text
    line = next(line for line in text.splitlines() if line.strip().startswith("selection: "))
    assert "8 galaxies with shapes" in line and "resolution R2 > 0.333" in line
    assert "too small a sample to be a calibration statement" in text
