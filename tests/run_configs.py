"""Run configurations that test modules in several folders share (a helper, not a test module)."""

#: a small noiseless run: 4 bundled galaxies, 2 shears x 2 rotations, 25x25 stamps, batches of 2
SMALL = {"galaxies": 4, "target": {"psf": {"kind": "kolmogorov", "fwhm": 0.8, "scale": 0.2}, "stamp_size": 25},
         "shears": [[0.02, 0.0], [0.0, -0.02]], "rotations": [0, 90], "noise": {"kind": "none"}, "batch_size": 2}
