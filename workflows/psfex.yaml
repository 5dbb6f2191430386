# A survey's own PSF model: a PSFEx model evaluated at each galaxy's position on the chip, on a
# slightly sheared pixel grid.
#
# psfex_model.psf (written by make_psfex_model.py beside this file; rerun it to regenerate the same
# file) is a PSFEx model of a 2048 x 4096-pixel chip: a Moffat PSF (beta 5) whose FWHM varies from
# 0.69" to 0.87" across the chip (0.76"-0.95" for the adaptive moments with the pixel) and whose
# anisotropy varies with position (PSF distortions from -0.09 to +0.08), fitted as a degree-2
# polynomial in the position and super-sampled (PSF_SAMP = 0.5: 71 x 71 samples 0.1" apart, taken
# exactly by the kernel).  Each galaxy sits at a
# position drawn uniformly over the chip from the run seed and its IDENT, and is seen on a local WCS
# with 0.2" pixels sheared by ~1% (dudy, dvdx), so shapes and PSF moments are taken to the sky.
# The store records position_x, position_y, wcs_jacobian, the PSF each galaxy was given
# (target_psf, psf_fwhm, psf_e1, psf_e2), and `shera-dask fit` reports m, c and the PSF leakage alpha.
#
#   shera-dask run workflows/psfex.yaml --out psfex.zarr
#   shera-dask fit psfex.zarr

catalog: bundled            # the 107 bundled real galaxies
galaxies: null
target:
  psf:
    kind: psfex
    path: psfex_model.psf   # relative to this file
    x: {uniform: [1, 2048]} # the galaxy's position in the model's pixel coordinates (1-based, as POLZERO)
    y: {uniform: [1, 4096]}
  wcs: {dudx: 0.2, dudy: 0.002, dvdx: 0.002, dvdy: 0.2}   # arcsec per pixel: replaces target.psf.scale
  zeropoint: 30.0           # magnitude of one count
  mag_offset: -0.03         # F814W -> i (paper section 6.1)
  stamp_size: 41
shears: null                # the 14 default (g1, g2) pairs, |g| <= 0.05
rotations: [0, 90]
noise: {kind: white, variance: 0.52, realizations: 1}
seed: 20121
batch_size: null
out: psfex.zarr
cluster: {kind: local, workers: 2}
