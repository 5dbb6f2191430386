# The paper's case: SDSS i-band (Mandelbaum et al. 2012, sections 6 and 9).
#
# Target PSF: the SDSS i-band PSF reconstructed at the position of COSMOS 147246
# (51x51 stamp at 0.396", soft bias 1000 subtracted; FWHM 1.20").  Photometry:
# mag = 22.5 - 2.5 log10(nanomaggies) with a typical DR8 i-band calibration of
# 0.0063 nanomaggies per count, i.e. a zeropoint of 22.5 - 2.5 log10(0.0063) = 28.0
# (appendix A.4), after the F814W -> SDSS i offset of -0.03 mag (section 6.1).
# Noise: uncorrelated Gaussian sky noise sigma^2 = sky/gain + dark variance
# (E:skyvar) with representative i-band values: sky 189 counts/pixel
# (20.3 mag/arcsec^2), gain 4.7 e-/count, dark variance 6 counts^2.
# The paper's sample is the bright (F814W < 22.5) COSMOS galaxies; point
# `catalog:` at a full RealGalaxyCatalog FITS file to run it.  With the bundled
# galaxies (median F814W 25) most are too faint to pass the S/N cuts.
#
#   shera-dask run workflows/sdss.yaml --out sdss.zarr

catalog: bundled
target:
  psf:
    kind: stamp
    path: bundled:shera/147246.0_150.416558_1.998697.sdsspsf.fits
    bias: 1000
    scale: 0.396
  zeropoint: 28.0
  mag_offset: -0.03
  stamp_size: 29            # the section 4.1 rule gives <= 29 pixels for 95% of the sample
shears: null                # the 14 default pairs
rotations: [0, 90]
noise: {kind: sky, sky: 189.0, gain: 4.7, dark_variance: 6.0, realizations: 1}
seed: 20121
batch_size: null          # galaxies per task and Zarr chunk; null: automatic (ceil(n/16) within 4..64)
out: sdss.zarr
cluster: {kind: local, workers: 2}
