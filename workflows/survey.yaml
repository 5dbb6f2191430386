# A wide LSST/HSC-like survey: every galaxy seen through its own seeing, PSF anisotropy and depth.
#
# Each galaxy gets a Kolmogorov PSF drawn from the run seed and its IDENT
# (numpy SeedSequence((seed, IDENT, stream, parameter)): the same galaxy gets the same
# PSF whatever the workers or batches):
#   * seeing FWHM uniform in 0.55"-0.90" (the range of LSST/HSC i-band exposures; HSC
#     Wide median ~0.6", LSST design median ~0.7");
#   * a PSF shear g1, g2 each normal with sigma 0.012, i.e. PSF distortions
#     e = 2g/(1+g^2) of ~2.4% rms per component (a few per cent, as measured on
#     HSC / DES single-epoch PSFs before correction);
# on 0.2" pixels, with white sky noise whose variance varies from galaxy to galaxy
# (0.40-0.65 counts^2: 5-sigma point-source depth i ~ 26.6-26.9 at 0.7" seeing with the
# deep zeropoint; see config.DEEP_TARGET).  The store records what each galaxy was
# given: target_psf (galaxy, psf_y, psf_x), psf_fwhm / psf_e1 / psf_e2 / psf_sigma and
# sky_variance (galaxy); `shera-dask fit` adds the PSF leakage alpha to m and c.
#
#   shera-dask run workflows/survey.yaml --out survey.zarr

catalog: bundled            # the 107 bundled real galaxies
galaxies: null
target:
  psf:
    kind: population
    profile: kolmogorov
    scale: 0.2
    fwhm: {uniform: [0.55, 0.90]}
    g1: {normal: [0.0, 0.012]}
    g2: {normal: [0.0, 0.012]}
  zeropoint: 30.0           # magnitude of one count
  mag_offset: -0.03         # F814W -> i (paper section 6.1)
  stamp_size: 41            # target pixels (as deep.yaml; the 0.9" tail flags a few more STAMP_TOO_SMALL)
shears: null                # the 14 default (g1, g2) pairs, |g| <= 0.05
rotations: [0, 90]
noise: {kind: white, variance: {uniform: [0.40, 0.65]}, realizations: 1}
seed: 20121
batch_size: null
out: survey.zarr
cluster: {kind: local, workers: 2}
