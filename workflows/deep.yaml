# Deep ground-based survey (the default of `shera-dask run` without a configuration file).
#
# An LSST/HSC-like i-band coadd: Kolmogorov seeing of FWHM 0.8" on 0.2" pixels,
# 5-sigma point-source depth i = 26.8.  Counts are in arbitrary coadd units with a
# zeropoint of 30.0 (magnitude of one count); the white sky noise of 0.40 counts^2
# per pixel gives that depth for PSF-weighted photometry (see shera_dask/config.py,
# DEEP_TARGET).  0.8" rather than 0.7": at 0.7" the Kolmogorov PSF still has ~1.2%
# of its power where the COSMOS pseudo-deconvolution filter falls below 0.999, which
# fails the band-limit check (paper section 5.2) for most galaxies.
#
#   shera-dask run workflows/deep.yaml --out deep.zarr

catalog: bundled            # the 107 bundled real galaxies (COSMOS 26, 100533, AEGIS, 147246)
galaxies: null              # all of them
target:
  psf: {kind: kolmogorov, fwhm: 0.8, scale: 0.2}
  zeropoint: 30.0           # magnitude of one count
  mag_offset: -0.03         # F814W -> i (paper section 6.1)
  stamp_size: 41            # target pixels; the section 4.1 rule gives <= 41 for 92% of the sample
shears: null                # null: the 14 default (g1, g2) pairs, |g| <= 0.05 (config.default_shears)
rotations: [0, 90]          # the original / rotated pair of the shear estimator
noise: {kind: white, variance: 0.40, realizations: 1}
seed: 20121
batch_size: null          # galaxies per task and Zarr chunk; null: automatic (ceil(n/16) within 4..64)
out: deep.zarr
cluster: {kind: local, workers: 2}
