"""Tests of shera_dask.config.noise: the ``noise:`` section, its checks and the ``simulate`` flags."""

import argparse

import pytest

from shera_dask.config import NoiseConfig, add_noise_arguments, noise_config_from_args
from shera_dask.errors import ConfigError


def test_config_from_dict_roundtrip_and_variance():
    cfg = NoiseConfig.from_dict({"kind": "sky", "sky": 100, "gain": 4.0, "dark_variance": 2.0,
                                   "realizations": 3, "whiten": True, "on_shortfall": "flag",
                                   "padding": "noise", "propagate": True})
    assert cfg.pixel_variance == pytest.approx(100 / 4.0 + 2.0)
    assert NoiseConfig.from_dict(cfg.to_dict()) == cfg
    assert NoiseConfig.from_dict(None).kind == "none"
    assert NoiseConfig.from_dict({"kind": "white", "variance": 0.5}).pixel_variance == 0.5


@pytest.mark.parametrize("bad, key", [
    ({"kind": "white", "variace": 1.0}, "noise.variace"),
    ({"kind": "gaussian"}, "noise.kind"),
    ({"kind": "white", "variance": 0.0}, "noise.variance"),
    ({"kind": "white", "variance": "lots"}, "noise.variance"),
    ({"kind": "sky", "sky": 10.0, "gain": -1.0}, "noise.gain"),
    ({"kind": "white", "variance": 1.0, "realizations": 0}, "noise.realizations"),
    ({"kind": "white", "variance": 1.0, "realizations": 2.5}, "noise.realizations"),
    ({"kind": "white", "variance": 1.0, "whiten": "maybe"}, "noise.whiten"),
    ({"kind": "none", "propagate": "yes"}, "noise.propagate"),
    ({"kind": "none", "whiten": True}, "noise.whiten"),
    ({"kind": "white", "variance": 1.0, "on_shortfall": "ignore"}, "noise.on_shortfall"),
    ({"kind": "white", "variance": 1.0, "padding": "mirror"}, "noise.padding"),
    ({"kind": "sky", "sky": float("nan")}, "noise.sky"),
])
def test_config_errors_name_the_key(bad, key):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        NoiseConfig.from_dict(bad)


def test_cli_flags():
    parser = argparse.ArgumentParser()
    add_noise_arguments(parser)
    args = parser.parse_args(["--noise", "sky", "--sky", "100", "--gain", "4", "--dark-variance", "2",
                              "--realizations", "3", "--whiten", "--seed", "7", "--padding", "noise"])
    cfg = noise_config_from_args(args)
    assert (cfg.kind, cfg.realizations, cfg.whiten, cfg.padding, args.seed) == ("sky", 3, True, "noise", 7)
    assert cfg.pixel_variance == pytest.approx(27.0)
    with pytest.raises(ConfigError, match="--noise-variance"):
        noise_config_from_args(parser.parse_args(["--noise", "white"]))
    # an existing --seed is left alone
    p2 = argparse.ArgumentParser()
    p2.add_argument("--seed", type=int, default=3)
    add_noise_arguments(p2)
    assert p2.parse_args([]).seed == 3


@pytest.mark.parametrize("bad", [
    {"kind": "white", "variance": 1.0, "symmetrize": 3},
    {"kind": "white", "variance": 1.0, "symmetrize": 2},
    {"kind": "white", "variance": 1.0, "symmetrize": 6.0},
    {"kind": "white", "variance": 1.0, "symmetrize": True},
    {"kind": "white", "variance": 1.0, "symmetrize": "4"},
    {"kind": "white", "variance": 1.0, "symmetrize": -4},
    {"kind": "white", "variance": 1.0, "symmetrize": 4, "whiten": True},
    {"kind": "none", "symmetrize": 4},
])
def test_symmetrize_config_errors_name_the_key(bad):
    with pytest.raises(ConfigError, match=r"noise\.symmetrize"):
        NoiseConfig.from_dict(bad)


def test_symmetrize_config_and_cli():
    cfg = NoiseConfig.from_dict({"kind": "white", "variance": 1.0, "symmetrize": 8, "on_shortfall": "flag"})
    assert cfg.symmetrize == 8 and NoiseConfig.from_dict(cfg.to_dict()) == cfg
    assert NoiseConfig.from_dict({"kind": "white", "variance": 1.0, "symmetrize": None}).symmetrize == 0
    assert NoiseConfig.from_dict({"kind": "white", "variance": 1.0}).symmetrize == 0
    parser = argparse.ArgumentParser()
    add_noise_arguments(parser)
    args = parser.parse_args(["--noise", "white", "--noise-variance", "2", "--symmetrize", "4"])
    assert noise_config_from_args(args).symmetrize == 4
    with pytest.raises(ConfigError, match=r"noise\.symmetrize"):
        noise_config_from_args(parser.parse_args(["--noise", "white", "--noise-variance", "2",
                                                    "--symmetrize", "5"]))
