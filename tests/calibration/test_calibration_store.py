"""`shera-dask fit` on a real run against the paper's formulas, for REGAUSS and for KSB; stores of an older
results revision; strict JSON; paired noise through the workflow.

One small noisy run of the bundled galaxies (2 noise realisations) measured with REGAUSS, then re-measured with
`shera-dask measure --estimator ksb` and `--estimator metacal`.  The paper's estimator
(tests/paper_calibration.py, written from section 9) and metacal's (tests/metacal_formula.py, Sheldon & Huff
2017) are applied to what the store holds, read with xarray, and compared with `fit --json`.
"""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import xarray as xr

from shera_dask import workflow
from shera_dask.cli import main
from shera_dask.config import RunConfig, default_shears

from metacal_formula import metacal_fit
from paper_calibration import paper_fit

CONFIG = {
    "catalog": "bundled",
    "galaxies": 24,
    "target": {"psf": {"kind": "kolmogorov", "fwhm": 0.6, "scale": 0.2}, "stamp_size": 33},
    "shears": [list(g) for g in default_shears()[::2]],     # 7 of the 14 default shears
    "rotations": [0, 90],
    "noise": {"kind": "white", "variance": 0.52, "realizations": 2},
    "seed": 11,
    "batch_size": 12,
}
#: R2 > 0.2 keeps more of the small bundled galaxies than the paper's 1/3 at this seeing
FIT = ["--json", "--no-save", "--bootstrap", "50", "--r2-min", "0.2"]


@pytest.fixture(scope="module")
def run(tmp_path_factory, client):
    path = tmp_path_factory.mktemp("calstore") / "run.zarr"
    summary = workflow.run(RunConfig.from_dict({**CONFIG, "out": str(path)}), client=client, progress=False)
    assert main(["measure", str(path), "--estimator", "ksb", "--workers", "1", "--quiet"]) == 0
    assert main(["measure", str(path), "--estimator", "metacal", "--workers", "1", "--quiet"]) == 0
    return path, summary


@pytest.fixture(scope="module")
def store(run):
    return run[0]


def test_run_summary_shows_both_fits_their_cuts_and_the_noise_bias(run, capsys):
    """The run's summary: the noiseless fit (paper weights) and the noisy one (its sigma_gamma cut in words,
    the noise bias), as `fit` gives them with the default cuts."""
    path, summary = run
    text = str(summary)
    assert summary.calibration is not None and summary.calibration_noisy is not None, text
    assert "shear calibration (noiseless; cuts " in text and "weights w_COSMOS/e_rms^2" in text
    assert "shear calibration (noisy; cuts " in text and "sigma_gamma = sigma_e/2 < 0.21" in text
    assert "weights w_COSMOS/(sigma_e^2 + e_rms^2)" in text and "noise bias (noisy m minus noiseless m" in text
    for noisy, result in ((False, summary.calibration), (True, summary.calibration_noisy)):
        capsys.readouterr()
        assert main(["fit", str(path), "--json", "--no-save", *(["--noisy"] if noisy else [])]) == 0
        d = json.loads(capsys.readouterr().out)
        assert d["m1"] == pytest.approx(float(result["m1"]), rel=1e-12)
        assert d["n_galaxies"] == int(result["n_galaxies"])


def _fit(capsys, path, *args):
    capsys.readouterr()
    assert main(["fit", str(path), *FIT, *args]) == 0
    return json.loads(capsys.readouterr().out, parse_constant=lambda c: pytest.fail(f"bare {c} in fit --json"))


def _estimator_dataset(path, name):
    """The store's measurements with estimator ``name``'s estimate as e1_corr, e2_corr, R2, sigma_e, flag."""
    ds = xr.open_zarr(str(path)).load()
    if name == "regauss":
        return ds
    grp = xr.open_zarr(str(path), group=f"measurements/{name}").load()
    c1, c2 = ("g1_corr", "g2_corr") if grp.attrs["kind"] == "shear" else ("e1_corr", "e2_corr")
    for key in (c1, c2, "R2", "sigma_e", "flag"):
        top = {c1: "e1_corr", c2: "e2_corr"}.get(key, key)
        for sfx in ("", "_noisy"):
            ds[top + sfx] = grp[key + sfx].assign_coords(galaxy=ds.galaxy)
    return ds


@pytest.mark.parametrize("estimator,kind", [("regauss", "distortion"), ("ksb", "shear")])
@pytest.mark.parametrize("noisy", [False, True])
def test_fit_json_equals_the_paper_formulas_on_a_store(store, capsys, estimator, kind, noisy):
    """Acceptance: the paper's formulas applied to the store's measurements give fit --json's galaxy counts,
    e_rms^2 to 3e-3 (the paper's e_rms keeps the applied shear; fit's default removes it) and m, c to 5e-4 at
    the fit's own responsivity; with --erms-shear kept everything to 1e-9."""
    args = (["--noisy"] if noisy else []) + ["--estimator", estimator]
    d = _fit(capsys, store, *args)
    kept = _fit(capsys, store, *args, "--erms-shear", "kept")
    ds = _estimator_dataset(store, estimator)
    ref = paper_fit(ds, noisy, kind, erms_shear="kept", r2_min=0.2)
    assert d["estimate_kind"] == kind and d["n_galaxies"] == ref["n_galaxies"] >= 8
    assert abs(d["e_rms"] ** 2 - ref["e_rms2"]) < 3e-3
    at_fit = paper_fit(ds, noisy, kind, erms_shear="kept", r2_min=0.2, responsivity=d["responsivity"])
    for key in ("m1", "m2", "c1", "c2"):
        assert abs(d[key] - at_fit[key]) < 5e-4, (key, d[key], at_fit[key])
        assert kept[key] == pytest.approx(ref[key], rel=1e-9, abs=1e-12), key
    assert kept["e_rms"] ** 2 == pytest.approx(ref["e_rms2"], rel=1e-9)
    # with the applied shear removed from e_rms as well, the independent implementation agrees exactly
    removed = paper_fit(ds, noisy, kind, erms_shear="removed", r2_min=0.2)
    assert d["e_rms"] ** 2 == pytest.approx(removed["e_rms2"], rel=1e-9)
    assert d["m1"] == pytest.approx(removed["m1"], rel=1e-9, abs=1e-12)
    if kind == "shear":
        assert d["responsivity"] == 1.0 and d["weights"] == "paper"
    if noisy:   # the bias budget and the sigma_e check come with every noisy fit
        assert d["n_galaxies_noise_bias"] == d["n_galaxies"]
        assert d["dm1_noise"] == pytest.approx(d["m1"] - d["m1_noiseless"], abs=1e-12)
        assert 0.7 < d["sigma_e_scatter_ratio"] < 2.0
        if kind == "shear":
            assert d["m1_responsivity"] == 0.0 and d["m2_responsivity"] == 0.0


@pytest.mark.parametrize("noisy", [False, True])
def test_fit_metacal_json_equals_the_metacal_formula_on_a_store(store, capsys, noisy):
    """`fit --estimator metacal --json` on the group that `shera-dask measure --estimator metacal` wrote: the
    formula g_hat = <R>^-1 <e> applied with xarray to the group gives the same galaxies, e_rms, <R> and m, c."""
    d = _fit(capsys, store, "--estimator", "metacal", *(["--noisy"] if noisy else []))
    ds = xr.open_zarr(str(store)).load()
    grp = xr.open_zarr(str(store), group="measurements/metacal").load()
    for key in ("e1_corr", "e2_corr", "R2", "sigma_e", "flag", "R11", "R12", "R21", "R22"):
        for sfx in ("", "_noisy"):
            ds[key + sfx] = grp[key + sfx].assign_coords(galaxy=ds.galaxy)
    ref = metacal_fit(ds, noisy, r2_min=0.2)
    assert d["estimate_kind"] == "metacal" and d["n_galaxies"] == ref["n_galaxies"] >= 8
    assert d["e_rms"] ** 2 == pytest.approx(ref["e_rms2"], rel=1e-9)
    for key in ("m1", "m2", "c1", "c2", "responsivity", "R11", "R12", "R21", "R22"):
        assert d[key] == pytest.approx(ref[key], rel=1e-9, abs=1e-12), key
    if noisy:   # the bias budget comes with the noisy fit (its noiseless side: the same images' noiseless R)
        assert d["n_galaxies_noise_bias"] == d["n_galaxies"] and d["responsivity_noiseless"] > 0.3


def test_fit_table_says_the_cut_and_the_estimator_in_words(store, capsys):
    for estimator, words, how in (
            ("regauss", "sigma_gamma = sigma_e/2 < 0.21", "gamma_hat = sum w (e_orig + e_rot) / (4 S_sh sum w)"),
            ("ksb", "sigma_g = sigma_e < 0.21", "g_hat = sum w (g_orig + g_rot) / (2 sum w)")):
        capsys.readouterr()
        assert main(["fit", str(store), "--noisy", "--no-save", "--bootstrap", "20", "--r2-min", "0.2",
                     "--estimator", estimator]) == 0
        text = capsys.readouterr().out
        assert "cuts applied: " in text and words in text and how in text
        assert "noise bias (noisy m minus the noiseless m of the same" in text
        assert "no selection bias by construction" in text


def test_fit_json_is_strict_json(store, capsys):
    """fit --json writes null, never a bare NaN, for what is not computed (alpha without PSF variation here)."""
    capsys.readouterr()
    assert main(["fit", str(store), *FIT, "--noisy"]) == 0
    out = capsys.readouterr().out
    assert "NaN" not in out and "Infinity" not in out
    d = json.loads(out, parse_constant=lambda c: pytest.fail(f"bare {c}"))
    assert d["alpha1"] is None and d["alpha1_err"] is None and d["alpha_reason"]


def test_a_store_of_revision_3_has_its_distortion_sigma_e_doubled_with_a_note(store, tmp_path, capsys):
    """An older store's REGAUSS sigma_e was GalSim's shear error: `fit` doubles it (and says so), so the fit of
    a revision-3 copy with sigma_e halved equals the fit of the store; KSB's (a shear error then and now) and a
    current store are left alone."""
    import zarr

    old = tmp_path / "old.zarr"
    shutil.copytree(store, old)
    meta = json.loads((old / "zarr.json").read_text())
    meta["attributes"]["results_revision"] = 3
    meta["attributes"]["shera_dask_store"] = 1   # stores of revision 3 had layout 1: no chunk records
    for records in old.glob("**/chunk_records"):
        shutil.rmtree(records)
    (old / "zarr.json").write_text(json.dumps(meta))
    root = zarr.open_group(str(old), mode="r+")
    for var in ("sigma_e", "sigma_e_noisy"):
        root[var][...] = root[var][...] / 2
    for name in ("regauss", "ksb"):   # groups of that time lack the attribute
        grp = zarr.open_group(str(old), path=f"measurements/{name}", mode="r+")
        grp.attrs.pop("sigma_e_convention", None)
        if name == "regauss":
            for var in ("sigma_e", "sigma_e_noisy"):
                grp[var][...] = grp[var][...] / 2
    zarr.consolidate_metadata(str(old))
    for args in ([], ["--estimator", "regauss"], ["--estimator", "ksb"]):
        capsys.readouterr()
        assert main(["fit", str(old), *FIT, "--noisy", *args]) == 0
        captured = capsys.readouterr()
        d = json.loads(captured.out)
        ref = _fit(capsys, store, "--noisy", *args)
        for key in ("m1", "m2", "c1", "c2", "e_rms", "n_galaxies", "m1_err"):
            assert d[key] == pytest.approx(ref[key], rel=1e-12), (args, key)
        doubled = "doubled here to the distortion's error" in captured.err
        assert doubled == (args != ["--estimator", "ksb"]), (args, captured.err)
        if doubled:
            assert captured.err.count("\n") == 1 and captured.err.startswith("shera-dask fit: note: ")
    capsys.readouterr()
    _fit(capsys, store, "--noisy")
    assert "doubled" not in capsys.readouterr().err


@pytest.mark.slow
def test_paired_noise_run_measures_the_noise_bias_more_precisely(store, tmp_path, client, capsys):
    """The same run with noise.paired: the same noise field in every shear set of a (galaxy, rotation,
    realisation) (noisy - noiseless equal across shear sets), the error of dm_noise several times smaller,
    and the noisy m consistent with the independent-noise run's."""
    path = tmp_path / "paired.zarr"
    workflow.run(RunConfig.from_dict({**CONFIG, "noise": {**CONFIG["noise"], "paired": True}, "out": str(path)}),
                 client=client, progress=False)
    ds = xr.open_zarr(str(path))
    field = (ds.noisy - ds.noiseless).isel(galaxy=slice(0, 3)).values
    # equal but for the float32 rounding of the stored images (noise rms ~0.7 counts)
    np.testing.assert_allclose(field, np.broadcast_to(field[:, :1], field.shape), rtol=0, atol=2e-6)
    assert not np.array_equal(field[:, :, 0], field[:, :, 1])           # rotations differ
    indep, paired = _fit(capsys, store, "--noisy"), _fit(capsys, path, "--noisy")
    for a in ("1", "2"):
        assert paired[f"dm{a}_noise_err"] < 0.5 * indep[f"dm{a}_noise_err"], (paired, indep)
        both = np.hypot(paired[f"m{a}_err"], indep[f"m{a}_err"])
        assert abs(paired[f"m{a}"] - indep[f"m{a}"]) < 3 * both
