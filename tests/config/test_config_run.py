"""Run configuration: defaults, YAML round trip, overrides, and the error messages."""

from __future__ import annotations

import math
import pathlib
import re

import numpy as np
import pytest
import yaml

from shera_dask.config import DEEP_TARGET, RunConfig, default_shears, load_config
from shera_dask.errors import ConfigError
from shera_dask.workflow import flux_from_magnitude

WORKFLOWS = __import__("pathlib").Path(__file__).resolve().parents[2] / "workflows"


def test_default_shears_cover_both_components_and_signs():
    g = np.array(default_shears())
    assert g.shape == (14, 2)
    amp = np.hypot(g[:, 0], g[:, 1])
    assert amp.max() <= 0.05 + 1e-12 and amp.min() > 0
    for comp in (0, 1):
        assert (g[:, comp] > 0.01).sum() >= 3 and (g[:, comp] < -0.01).sum() >= 3
    # the set is balanced: a constant additive bias cannot masquerade as m
    np.testing.assert_allclose(g.sum(axis=0), 0.0, atol=1e-5)
    assert len({tuple(p) for p in g}) == 14


def test_defaults_run_as_they_are():
    cfg = RunConfig()
    cfg.validate()  # target PSF, noise and cluster sections are accepted by their owners
    assert cfg.catalog == "bundled" and cfg.rotations == (0.0, 90.0)
    assert cfg.noise_config().realizations == 1
    assert cfg.target_psf().fwhm == pytest.approx(DEEP_TARGET["psf"]["fwhm"])
    assert cfg.target_psf().scale == pytest.approx(0.2)
    assert load_config(None) == cfg


def test_default_stamp_size_follows_the_paper_rule_on_the_sample():
    # paper section 4.1 rule applied to the bundled sample's catalogue radii: the default
    # stamp holds ~90% of the galaxies (documented in config.DEEP_TARGET)
    from shera_dask import stamps
    from shera_dask.catalog import open_catalog

    cfg = RunConfig()
    target = cfg.target_psf()
    r_half = open_catalog("bundled").table["r_half"]
    sizes = np.array([stamps.stamp_size(r, target.fwhm, 0.03, target.scale) for r in r_half if np.isfinite(r)])
    fraction = np.mean(sizes <= cfg.target.stamp_size)
    assert 0.85 <= fraction <= 0.97, fraction


def test_yaml_round_trip(tmp_path):
    cfg = RunConfig.from_dict({"galaxies": 5, "seed": 7, "shears": [[0.01, -0.02]], "rotations": [0, 45, 90],
                               "noise": {"kind": "sky", "sky": 100.0, "gain": 4.0, "realizations": 3}})
    path = tmp_path / "run.yaml"
    path.write_text(yaml.safe_dump(cfg.to_dict()))
    again = load_config(path)
    assert again == cfg
    assert again.shears == ((0.01, -0.02),) and again.rotations == (0.0, 45.0, 90.0)
    assert again.noise_config().pixel_variance == pytest.approx(25.0)


def test_overrides_and_cluster_fields(tmp_path):
    path = tmp_path / "run.yaml"
    path.write_text("batch_size: 3\ncluster: local\n")
    cfg = load_config(path, out=str(tmp_path / "x.zarr"), seed=11, batch_size=None,
                      **{"cluster.workers": 1, "cluster.kind": None})
    assert cfg.batch_size == 3 and cfg.seed == 11 and cfg.out.endswith("x.zarr")
    assert cfg.cluster == {"kind": "local", "workers": 1}
    assert cfg.cluster_config().workers == 1


@pytest.mark.parametrize("name", ["deep.yaml", "sdss.yaml"])
def test_bundled_workflows_validate(name):
    cfg = load_config(WORKFLOWS / name)
    assert len(cfg.shears) == 14 and cfg.rotations == (0.0, 90.0)
    target = cfg.target_psf()
    assert target.image(cfg.target.stamp_size).sum() == pytest.approx(1.0, abs=1e-6)


def test_sdss_workflow_is_the_papers_case():
    cfg = load_config(WORKFLOWS / "sdss.yaml")
    target = cfg.target_psf()
    assert target.scale == pytest.approx(0.396)
    assert 1.0 < target.fwhm < 1.5                       # SDSS seeing of the 147246 PSF
    assert cfg.target.mag_offset == pytest.approx(-0.03)  # F814W -> SDSS i
    noise = cfg.noise_config()
    assert noise.pixel_variance == pytest.approx(189.0 / 4.7 + 6.0)  # E:skyvar


@pytest.mark.parametrize("data, key", [
    ({"batch_sise": 4}, "batch_sise"),
    ({"batch_size": 0}, "batch_size"),
    ({"batch_size": 2.5}, "batch_size"),
    ({"seed": -1}, "seed"),
    ({"shears": [[0.9, 0.9]]}, "shears[0]"),
    ({"shears": [[0.01]]}, "shears[0]"),
    ({"shears": [[0.01, "a"]]}, "shears[0][1]"),
    ({"rotations": []}, "rotations"),
    ({"rotations": [0, 0]}, "rotations"),
    ({"target": {"stamp_size": 4}}, "target.stamp_size"),
    ({"target": {"zeropoint": "x"}}, "target.zeropoint"),
    ({"target": {"fwhm": 0.7}}, "target.fwhm"),
    ({"target": {"psf": {"kind": "airy", "fwhm": 1.0, "scale": 0.2}}}, "target.psf"),
    ({"target": {"psf": {"kind": "gaussian", "scale": 0.2}}}, "target.psf"),
    ({"target": {"psf": {"kind": "stamp", "path": "/nonexistent.fits", "scale": 0.2}}}, "target.psf"),
    ({"noise": {"kind": "white", "variance": -1.0}}, "noise"),
    ({"noise": {"kind": "pink"}}, "noise"),
    ({"measurement": {"method": "ksb"}}, "measurement.method"),
    ({"pseudo_deconvolve": "yes"}, "pseudo_deconvolve"),
    ({"cluster": {"kind": "local", "workers": 0}}, "cluster.workers"),
    ({"store": {"images": "some"}}, "store.images"),
    ({"store": {"image": "all"}}, "store.image"),
])
def test_bad_values_name_the_key(data, key):
    with pytest.raises(ConfigError) as err:
        RunConfig.from_dict(data)
    assert key in str(err.value)
    assert "\n" not in str(err.value)


def test_unknown_key_suggests_the_right_one():
    with pytest.raises(ConfigError, match="did you mean 'batch_size'"):
        RunConfig.from_dict({"batch_sise": 4})


def test_bad_yaml_file(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "missing.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("seed: [1,\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config(bad)
    bad.write_text("- 1\n- 2\n")
    with pytest.raises(ConfigError, match="mapping"):
        load_config(bad)


def test_relative_catalogue_path_resolves_against_the_yaml_file(tmp_path):
    import shutil

    from shera_dask.catalog import bundled_path

    src = bundled_path("cosmos/test_catalog.fits")
    (tmp_path / "cat").mkdir()
    for name in ("test_catalog.fits", "test_images.fits"):
        shutil.copy(src.parent / name, tmp_path / "cat" / name)
    path = tmp_path / "run.yaml"
    path.write_text("catalog: cat/test_catalog.fits\n")
    cfg = load_config(path)
    assert cfg.catalog == str((tmp_path / "cat" / "test_catalog.fits").resolve())


def test_flux_from_magnitude():
    # one count at the zeropoint; 2.5 mag brighter is 10x; NaN stays NaN
    assert flux_from_magnitude(27.0, 27.0) == pytest.approx(1.0)
    assert flux_from_magnitude(24.5, 27.0) == pytest.approx(10.0)
    assert math.isnan(float(flux_from_magnitude(np.nan, 27.0)))
    # SDSS form (paper A.4): counts = nanomaggies / (nanomaggies per count)
    mag, c = np.array([18.0, 21.3]), 0.0063
    nmgy = 10 ** (-0.4 * (mag - 22.5))
    np.testing.assert_allclose(flux_from_magnitude(mag, 22.5 - 2.5 * np.log10(c)), nmgy / c, rtol=1e-12)


def test_automatic_batch_size():
    cfg = RunConfig()
    assert cfg.batch_size is None
    # ~16 tasks for small runs, within 4..64 galaxies per task
    assert [cfg.batch_size_for(n) for n in (1, 10, 107, 1000, 2000, 17706)] == [4, 4, 7, 63, 64, 64]
    assert RunConfig.from_dict({"batch_size": "auto"}).batch_size is None
    assert RunConfig.from_dict({"batch_size": None}).batch_size is None
    assert RunConfig.from_dict({"batch_size": 3}).batch_size_for(17706) == 3
    assert RunConfig.from_dict(RunConfig().to_dict()).batch_size is None  # the stored form round-trips


@pytest.mark.parametrize("psf, key", [
    ({"kind": "kolmogorov", "fwhm": "0.8 arcsec", "scale": 0.2}, "target.psf.fwhm"),
    ({"kind": "kolmogorov", "fwhm": [0.8], "scale": 0.2}, "target.psf.fwhm"),
    ({"kind": "moffat", "fwhm": 0.8, "beta": "x", "scale": 0.2}, "target.psf.beta"),
    ({"kind": "gaussian", "fwhm": 0.8, "scale": "0.2 arcsec"}, "target.psf.scale"),
    ({"kind": "stamp", "path": "bundled:shera/shera_target_PSF.fits", "bias": "1000 counts", "scale": 0.396},
     "target.psf.bias"),
    ({"kind": ["kolmogorov"], "fwhm": 0.8, "scale": 0.2}, "target.psf.kind"),
])
def test_every_psf_value_of_the_wrong_type_names_its_key(psf, key):
    with pytest.raises(ConfigError, match=rf"^config key '{re.escape(key)}': must be"):
        RunConfig.from_dict({"target": {"psf": psf}})


@pytest.mark.parametrize("section, key", [
    ({"noise": {"kind": "white", "variance": "0.4 counts"}}, "noise.variance"),
    ({"noise": {"kind": "white", "variance": 0.4, "realizations": "2"}}, "noise.realizations"),
    ({"cluster": {"kind": "local", "workers": "2"}}, "cluster.workers"),
])
def test_noise_and_cluster_values_name_their_key(section, key):
    with pytest.raises(ConfigError, match=rf"^config key '{re.escape(key)}': must be"):
        RunConfig.from_dict(section)


def test_the_readme_route_to_a_real_calibration_is_a_valid_configuration():
    """README "A real calibration": its run configuration parses as written (the catalogue path aside)."""
    readme = (pathlib.Path(__file__).resolve().parents[2] / "README.md").read_text()
    section = readme[readme.index("## A real calibration"):]
    block = re.search(r"```yaml\n(.*?)```", section, re.S).group(1)
    mapping = yaml.safe_load(block)
    assert mapping["catalog"].endswith("real_galaxy_catalog_25.2.fits")
    config = RunConfig.from_dict({**mapping, "catalog": "bundled"})
    assert config.galaxies == 5000 and config.noise_config().realizations == 2


def test_the_sections_are_parsed_once_and_travel_with_a_pickle(monkeypatch):
    """validate() parses noise, cluster, target PSF, conditions and estimators once; later calls return the
    same objects, equality ignores them, and a pickle (what a worker gets) carries them: the worker parses
    nothing again."""
    import pickle

    import shera_dask.config.run as run_module

    config = RunConfig.from_dict({"galaxies": 3})
    assert config.noise_config() is config.noise_config()
    assert config.cluster_config() is config.cluster_config()
    assert config.psf_source() is config.psf_source()
    assert config.conditions() is config.conditions()
    assert config.conditions().psf is config.psf_source() and config.conditions().noise is config.noise_config()
    assert config.estimators()[0] is config.estimators()[0]
    again = pickle.loads(pickle.dumps(config))
    assert again == config and hash(again) == hash(config)

    def parse_again(*args, **kwargs):
        raise AssertionError("a section parsed again on the worker")

    for name in ("target_psf_source", "split_noise", "resolve_estimator"):
        monkeypatch.setattr(run_module, name, parse_again)
    monkeypatch.setattr(run_module.NoiseConfig, "from_dict", parse_again)
    monkeypatch.setattr(run_module.ClusterConfig, "from_dict", parse_again)
    assert again.noise_config() == config.noise_config() and again.noise_config() is not config.noise_config()
    assert again.psf_source().target.fwhm == config.psf_source().target.fwhm
    assert again.conditions().psf is again.psf_source()
    assert again.cluster_config() == config.cluster_config()
    assert [e.name for e in again.estimators()] == [e.name for e in config.estimators()]
    monkeypatch.undo()
    assert RunConfig.from_dict(config.to_dict()) == config
