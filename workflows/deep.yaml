# Deep ground-based survey (the default of `shera-dask run` without a configuration file).
#
# An LSST/HSC-like i-band coadd: Kolmogorov seeing of FWHM 0.7" on 0.2" pixels,
# 5-sigma point-source depth i = 26.8.  Counts are in arbitrary coadd units with a
# zeropoint of 30.0 (magnitude of one count); the white sky noise of 0.52 counts^2
# per pixel gives that depth for PSF-weighted photometry (see shera_dask/config/defaults.py,
# DEEP_TARGET).  The band-limit check passes for every bundled galaxy (the bound on
# the pixel error from the band limit is <= 1e-10 of the flux; docs/interfaces.md).
#
#   shera-dask run workflows/deep.yaml --out deep.zarr

catalog: bundled            # the 107 bundled real galaxies (COSMOS 26, 100533, AEGIS, 147246)
galaxies: null              # all of them
target:
  psf: {kind: kolmogorov, fwhm: 0.7, scale: 0.2}
  zeropoint: 30.0           # magnitude of one count
  mag_offset: -0.03         # F814W -> i (paper section 6.1)
  stamp_size: 41            # target pixels; the section 4.1 rule gives <= 41 for 92% of the sample
shears: null                # null: the 14 default (g1, g2) pairs, |g| <= 0.05 (config.default_shears)
rotations: [0, 90]          # the original / rotated pair of the shear estimator
noise: {kind: white, variance: 0.52, realizations: 1}
seed: 20121
batch_size: null          # galaxies per task and Zarr chunk; null: automatic (ceil(n/16) within 4..64)
out: deep.zarr
cluster: {kind: local, workers: 2}
