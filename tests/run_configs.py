"""Run configurations that test modules in several folders share (a helper, not a test module)."""

#: a small noiseless run: 4 bundled galaxies, 2 shears x 2 rotations, 25x25 stamps, batches of 2
SMALL = {"galaxies": 4, "target": {"psf": {"kind": "kolmogorov", "fwhm": 0.8, "scale": 0.2}, "stamp_size": 25},
         "shears": [[0.02, 0.0], [0.0, -0.02]], "rotations": [0, 90], "noise": {"kind": "none"}, "batch_size": 2}


def noisy_run(**changes) -> dict:
    """A small noisy run of the bundled sample (a configuration mapping): 2 shears x 2 rotations, white noise
    of variance 0.4, 33x33 stamps, one local worker without a dashboard; ``changes`` replace top-level keys
    (``galaxies``, ``batch_size``, ``measurement``...)."""
    base = {
        "catalog": "bundled",
        "galaxies": 4,
        "target": {"psf": {"kind": "kolmogorov", "fwhm": 0.8, "scale": 0.2}, "zeropoint": 30.0,
                   "mag_offset": -0.03, "stamp_size": 33},
        "shears": [[0.02, 0.0], [0.0, -0.02]],
        "rotations": [0, 90],
        "noise": {"kind": "white", "variance": 0.4, "realizations": 1},
        "seed": 5,
        "batch_size": 2,
        "cluster": {"kind": "local", "workers": 1, "dashboard": False},
    }
    return {**base, **changes}
