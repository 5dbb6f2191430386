"""ConfigError carries the offending key as data (``key``, ``value``, ``message``).

The expected messages below are recorded output, not computed by the code under test: they are what
``str(exc)`` (the line the command line prints) was for each configuration before the key became an
attribute, recorded by running these configurations on the previous version.  The key paths are what
those messages name.
"""

import pickle

import pytest

from shera_dask.config import ClusterConfig, NoiseConfig, RunConfig
from shera_dask.errors import ConfigError, SheraError

_WCS = {"dudx": 0.2, "dudy": 0.0, "dvdx": 0.0, "dvdy": 0.2}


# ----------------------------------------------------------------------------- the class

def test_a_plain_message_reads_as_given_and_has_no_key():
    exc = ConfigError("configuration file 'x.yaml' not found")
    assert str(exc) == "configuration file 'x.yaml' not found"
    assert exc.key is None and exc.message == str(exc) and not exc.has_value
    assert isinstance(exc, ValueError) and isinstance(exc, SheraError)


def test_a_keyed_error_reads_config_key_path_message():
    exc = ConfigError("must be positive, got -1.0", key="target.psf.fwhm", value=-1.0)
    assert str(exc) == "config key 'target.psf.fwhm': must be positive, got -1.0"
    assert (exc.key, exc.value, exc.message) == ("target.psf.fwhm", -1.0, "must be positive, got -1.0")
    assert exc.has_value and exc.args == (str(exc),)


def test_under_qualifies_the_key_and_takes_the_configuration_form():
    local = ConfigError("must be > 0 (got 0.0)", key="variance", value=0.0,
                        text="noise.variance: must be > 0 (got 0.0)")
    assert str(local) == "noise.variance: must be > 0 (got 0.0)" and local.key == "variance"
    qualified = local.under("noise")
    assert qualified.key == "noise.variance" and qualified.value == 0.0
    assert str(qualified) == "config key 'noise.variance': must be > 0 (got 0.0)"
    assert str(local) == "noise.variance: must be > 0 (got 0.0)"  # the original is left as it was
    assert ConfigError("give either jobs or min_jobs/max_jobs").under("cluster").key == "cluster"
    assert ConfigError("must be a pair", key="[0]").under("shears").key == "shears[0]"
    assert ConfigError("x", key="b").under("a").under("top").key == "top.a.b"


def test_under_keeps_a_subclass_and_its_attributes():
    class Special(ConfigError):
        pass

    exc = Special("bad", key="k")
    exc.extra = 3
    moved = exc.under("s")
    assert type(moved) is Special and moved.extra == 3 and moved.key == "s.k"


def test_a_config_error_pickles_with_its_key():
    exc = pickle.loads(pickle.dumps(ConfigError("must be > 0", key="noise.variance", value=0.0)))
    assert (str(exc), exc.key, exc.value, exc.message) == (
        "config key 'noise.variance': must be > 0", "noise.variance", 0.0, "must be > 0")


# ----------------------------------------------------------------------------- through RunConfig.from_dict

# (configuration, the key path, the recorded message)
RECORDED = [
    ({'noise': {'kind': 'white', 'variance': 1.0, 'sky_level': 3}},
     'noise.sky_level',
     "config key 'noise.sky_level': unknown key (known: kind, variance, sky, gain, "
     'dark_variance, realizations, whiten, symmetrize, on_shortfall, padding, '
     'correlation, propagate, paired)'),
    ({'noise': {'kind': 'white', 'variance': 0.0}},
     'noise.variance',
     "config key 'noise.variance': must be > 0 for kind 'white' (got 0.0)"),
    ({'noise': {'kind': 'white', 'variance': 1.0, 'realizations': 0}},
     'noise.realizations',
     "config key 'noise.realizations': must be >= 1 when noise is added (got 0)"),
    ({'noise': {'kind': 'white', 'variance': 1.0, 'whiten': 'maybe'}},
     'noise.whiten',
     "config key 'noise.whiten': must be true or false (got 'maybe')"),
    ({'noise': {'kind': 'gaussian'}},
     'noise.kind',
     "config key 'noise.kind': must be one of none, white, sky, poisson (got "
     "'gaussian')"),
    ({'noise': {'kind': 'white', 'variance': 1.0, 'symmetrize': 3}},
     'noise.symmetrize',
     "config key 'noise.symmetrize': must be 0 (off) or an even integer >= 4 (N-fold "
     'symmetry) (got 3)'),
    ({'noise': {'kind': 'white', 'variance': {'uniform': [2, 1]}}},
     'noise.variance',
     "config key 'noise.variance': uniform [low, high] needs low <= high, got "
     "{'uniform': [2, 1]}"),
    ({'cluster': {'kind': 'local', 'wrokers': 2}},
     'cluster',
     "config key 'cluster': unknown key(s) 'wrokers'; allowed: kind, workers, "
     'threads_per_worker, memory_limit, jobs, min_jobs, max_jobs, options, dashboard, '
     'connect_timeout, worker_timeout'),
    ({'cluster': {'kind': 'local', 'workers': 0}},
     'cluster.workers',
     "config key 'cluster.workers': must be an integer >= 1, got 0"),
    ({'cluster': {'kind': ''}},
     'cluster.kind',
     "config key 'cluster.kind': must be a non-empty string, got ''"),
    ({'cluster': {'kind': 'local', 'dashboard': 'yes'}},
     'cluster.dashboard',
     "config key 'cluster.dashboard': must be true or false, got 'yes'"),
    ({'cluster': {'kind': 'local', 'jobs': 2, 'min_jobs': 1, 'max_jobs': 2}},
     'cluster',
     "config key 'cluster': give either jobs (fixed) or min_jobs/max_jobs (adaptive), "
     'not both'),
    ({'cluster': {'kind': 'local', 'min_jobs': 3, 'max_jobs': 2}},
     'cluster.min_jobs',
     "config key 'cluster.min_jobs': (3) exceeds cluster.max_jobs (2)"),
    ({'cluster': {'kind': 'local', 'options': {'memroy': '2GB', 'env_extra': ['x']}}},
     'cluster.options.env_extra',
     "config key 'cluster.options.env_extra': is a deprecated dask-jobqueue name: use "
     "'job_script_prologue' instead"),
    ({'target': {'psf': {'kind': 'kolmogorov', 'fwhm': 0.8, 'scale': 0.2, 'fwmh': 1}}},
     'target.psf',
     "config key 'target.psf': target PSF (kolmogorov): unknown key 'fwmh' (did you "
     "mean 'fwhm'?); allowed: kind, scale, fwhm, g1, g2"),
    ({'target': {'psf': {'kind': 'kolmogorov', 'fwhm': -1, 'scale': 0.2}}},
     'target.psf.fwhm',
     "config key 'target.psf.fwhm': must be positive, got -1.0"),
    ({'target': {'psf': {'kind': 'kolmogorov', 'scale': 0.2}}},
     'target.psf',
     "config key 'target.psf': target PSF of kind 'kolmogorov' needs 'fwhm' (arcsec)"),
    ({'target': {'psf': {'kind': 'airy', 'fwhm': 0.8, 'scale': 0.2}}},
     'target.psf',
     "config key 'target.psf': target PSF: unknown kind 'airy'; use one of stamp, "
     'gaussian, kolmogorov, moffat'),
    ({'target': {'psf': {'kind': 'psfex', 'path': '/nonexistent.psf', 'x': 1, 'y': 1, 'scale': 0.2}}},
     'target.psf.path',
     "config key 'target.psf.path': psfex model '/nonexistent.psf' not found"),
    ({'target': {'psf': {'kind': 'population', 'profile': 'gaussian', 'fwhm': {'uniform': [0.5, 0.9]}, 'scale': 0.2, 'bogus': 1}}},
     'target.psf',
     "config key 'target.psf': target PSF (population, gaussian): unknown keys "
     "['bogus']; allowed: fwhm, g1, g2"),
    ({'target': {'psf': {'kind': 'kolmogorov', 'fwhm': 0.8}, 'wcs': {**_WCS, 'dudz': 1}}},
     'target.wcs.dudz',
     "config key 'target.wcs.dudz': unknown key (did you mean 'dudy'?); allowed: "
     'dudx, dudy, dvdx, dvdy'),
    ({'target': {'psf': {'kind': 'kolmogorov', 'fwhm': 0.8}, 'wcs': {'dudx': 0.2}}},
     'target.wcs',
     "config key 'target.wcs': needs all of dudx, dudy, dvdx, dvdy (arcsec per "
     'pixel); missing dudy, dvdx, dvdy'),
    ({'target': {'psf': {'kind': 'kolmogorov', 'fwhm': 0.8}, 'wcs': {'dudx': {'uniform': [1]}, 'dudy': 0.0, 'dvdx': 0.0, 'dvdy': 0.2}}},
     'target.wcs.dudx',
     "config key 'target.wcs.dudx': uniform needs two finite numbers, got {'uniform': "
     '[1]}'),
    ({'target': {'psf': {'kind': 'kolmogorov', 'fwhm': 0.8}, 'wcs': {'dudx': 0.0, 'dudy': 0.0, 'dvdx': 0.0, 'dvdy': 0.0}}},
     'target.wcs',
     "config key 'target.wcs': local WCS Jacobian [[0.0, 0.0], [0.0, 0.0]] is "
     'singular (det 0 arcsec^2)'),
    ({'measurement': {'method': 'native', 'estimatorz': ['regauss']}},
     'measurement.estimatorz',
     "config key 'measurement.estimatorz': unknown key (did you mean 'estimators'?); "
     'allowed: method, estimators'),
    ({'measurement': {'method': 'fast'}},
     'measurement.method',
     "config key 'measurement.method': must be 'native' or 'galsim', got 'fast'"),
    ({'measurement': {'estimators': ['nope']}},
     'measurement.estimators[0]',
     "config key 'measurement.estimators[0]': unknown estimator 'nope': built-ins are "
     'regauss, ksb, bj, linear, metacal; a plugin is given as '
     "'package.module:function', got 'nope'"),
    ({'target': {'stamp_size': 3}},
     'target.stamp_size',
     "config key 'target.stamp_size': must be an integer >= 8, got 3"),
    ({'shears': [[0.9, 0.9]]},
     'shears[0]',
     "config key 'shears[0]': reduced shear needs |g| < 1, got [0.9, 0.9]"),
    ({'galaxies': 0},
     'galaxies',
     "config key 'galaxies': must be an integer >= 1, got 0"),
    ({'tagret': {}},
     'tagret',
     "config key 'tagret': unknown key (did you mean 'target'?); allowed: catalog, "
     'galaxies, repeat, target, shears, rotations, noise, seed, batch_size, out, '
     'pseudo_deconvolve, measurement, cluster, store'),

]


@pytest.mark.parametrize("config, key, message", RECORDED, ids=[k for _, k, _ in RECORDED])
def test_run_configuration_errors_carry_the_key_and_keep_their_message(config, key, message):
    with pytest.raises(ConfigError) as info:
        RunConfig.from_dict(config)
    assert info.value.key == key
    assert str(info.value) == message
    assert str(info.value) == f"config key '{key}': {info.value.message}"


def test_a_bad_value_is_carried_as_data():
    with pytest.raises(ConfigError) as info:
        RunConfig.from_dict({"target": {"psf": {"kind": "kolmogorov", "fwhm": -1, "scale": 0.2}}})
    assert info.value.value == -1.0
    with pytest.raises(ConfigError) as info:
        RunConfig.from_dict({"noise": {"kind": "white", "variance": 1.0, "whiten": "maybe"}})
    assert info.value.value == "maybe"
    with pytest.raises(ConfigError) as info:
        RunConfig.from_dict({"cluster": {"kind": "local", "dashboard": "yes"}})
    assert info.value.value == "yes"


# ----------------------------------------------------------------------------- sections on their own

# (check, argument, the local key, the recorded message): the section's own wording, as
# ``shera-dask simulate`` flags and ``shera-dask cluster-script`` print it
STANDALONE = [
    (NoiseConfig.from_dict, {"kind": "white", "variance": 0.0}, "variance",
     "noise.variance: must be > 0 for kind 'white' (got 0.0)"),
    (NoiseConfig.from_dict, {"kind": "white", "variace": 1}, "variace",
     "noise.variace: unknown key (known: kind, variance, sky, gain, dark_variance, realizations, whiten, "
     "symmetrize, on_shortfall, padding, correlation, propagate, paired)"),
    (NoiseConfig.from_dict, [1], None, "noise: must be a mapping, got list"),
    (ClusterConfig.from_dict, {"kind": ""}, "kind", "cluster.kind must be a non-empty string, got ''"),
    (ClusterConfig.from_dict, {"kind": "local", "workers": 0}, "workers",
     "cluster.workers must be an integer >= 1, got 0"),
    (ClusterConfig.from_dict, {"wrokers": 1}, None,
     "cluster: unknown key(s) 'wrokers'; allowed: kind, workers, threads_per_worker, memory_limit, jobs, "
     "min_jobs, max_jobs, options, dashboard, connect_timeout, worker_timeout"),
    (ClusterConfig.from_dict, {"min_jobs": 3, "max_jobs": 2}, "min_jobs",
     "cluster.min_jobs (3) exceeds cluster.max_jobs (2)"),
    (ClusterConfig.from_dict, {"jobs": 2, "min_jobs": 1, "max_jobs": 2}, None,
     "cluster: give either jobs (fixed) or min_jobs/max_jobs (adaptive), not both"),
    (ClusterConfig.from_dict, {"options": {"env_extra": 1}}, "options.env_extra",
     "cluster.options.env_extra is a deprecated dask-jobqueue name: use 'job_script_prologue' instead"),
]


@pytest.mark.parametrize("check, arg, key, message", STANDALONE)
def test_a_section_on_its_own_keeps_its_wording_and_a_local_key(check, arg, key, message):
    with pytest.raises(ConfigError) as info:
        check(arg)
    assert info.value.key == key
    assert str(info.value) == message


def test_noise_flags_name_the_noise_key():
    with pytest.raises(ConfigError) as info:
        NoiseConfig(kind="white", variance=-1.0)
    assert info.value.key == "variance" and info.value.value == -1.0
    assert str(info.value) == "noise.variance: must be finite and >= 0 (got -1.0)"


def test_a_hyphenated_option_name_is_the_key():
    # a deliberate change: the key was recovered from the message by a pattern that stopped at the
    # hyphen, and the message read "config key 'cluster': cluster.options.env-extra is a deprecated ..."
    with pytest.raises(ConfigError) as info:
        RunConfig.from_dict({"cluster": {"kind": "local", "options": {"env-extra": ["x"]}}})
    assert info.value.key == "cluster.options.env-extra"
    assert str(info.value) == ("config key 'cluster.options.env-extra': is a deprecated dask-jobqueue name: "
                               "use 'job_script_prologue' instead")
