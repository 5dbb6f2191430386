"""Noise: survey noise models, seeded realisations, and the COSMOS correlated noise.

Paper sections 6.4 (the input's correlated noise), 8.5 (its shear) and 10 (the
survey noise).  One module per concept:

* :mod:`~shera_dask.noise.config`: the run configuration's ``noise:`` section
  (:class:`NoiseConfig`, :data:`NOISE_KINDS`) and the matching ``shera-dask
  simulate`` flags (:func:`add_noise_arguments`, :func:`noise_config_from_args`);
* :mod:`~shera_dask.noise.realizations`: seeded noise realisations of the output
  images (:func:`noise_realizations`; the streams: :mod:`shera_dask.streams`):
  every random stream comes from ``SeedSequence((seed, galaxy_id, variant,
  realization))``, so the numbers do not depend on batching or worker count;
* :mod:`~shera_dask.noise.correlated`: correlated noise on the input (COSMOS)
  grid: the bundled correlation function (:data:`COSMOS_CF_PATH`,
  :func:`cosmos_correlation`), correlated Gaussian fields
  (:func:`correlated_noise`), an estimate of the correlation function from a
  stamp's empty pixels (:func:`correlation_from_pixels`) and noise padding
  (:func:`pad_with_noise`);
* :mod:`~shera_dask.noise.propagation`: that noise through the (linear)
  reconvolution kernel (:func:`correlation_power`, :func:`cross_power`,
  :func:`propagated_noise_power`, :func:`cropped_noise_power`,
  :func:`rfft_weights`, :func:`output_correlation`, :func:`noise_summary`,
  :func:`noise_field_through_transfer`), and the normalisation of "power" that
  the package uses throughout;
* :mod:`~shera_dask.noise.shaping`: whitening (:func:`whitening_shortfall`,
  :func:`whitening_noise`) and N-fold symmetrization, the cheaper alternative
  (:func:`symmetrized_power`, :func:`symmetrization_shortfall`,
  :func:`symmetrizing_noise`);
* :mod:`~shera_dask.noise.shear_test`: the section 8.5 test
  (:func:`cosmos_noise_shear_test`, :func:`cosmos_noise_shear_validation`).

A new noise model touches this package -- its draw in
:func:`~shera_dask.noise.realizations.noise_realizations` and its kind and checks in
:mod:`~shera_dask.noise.config` -- and the configuration schema (the ``noise``
entry of :class:`shera_dask.config.RunConfig`) only; docs/interfaces.md shows a worked
example.

Recipe for the workflow (one galaxy ``g``, catalogue IDENT ``ident``)
--------------------------------------------------------------------
::

    xi = cosmos_correlation(g.noise_variance)            # or correlation_from_pixels(g.image)
    if cfg.padding == "noise":                            # before the kernel
        stamp = pad_with_noise(g.image, n_c, xi, None, rng_for(seed, ident, PADDING_STREAM, 0))
    T, qx, qy, _ = kernel.transfer_function(psf, target, jac, pixel_scale=..., size=M)
    power = propagated_noise_power(xi, T, qx, qy, flux_scale=flux / input_flux)   # n_input=None
    summary = noise_summary(power)                        # per (shear, rotation): store it
    shortfall = whitening_shortfall(power, cfg.pixel_variance)   # > 0: flag (on_shortfall "flag")
    # symmetrize instead of whiten: symmetrization_shortfall(power, cfg.symmetrize, cfg.pixel_variance)
    noisy = noise_realizations(images, cfg, seed=seed, galaxy_id=ident,
                               propagated_power=power if (cfg.whiten or cfg.symmetrize) else None)
"""

from .config import (
    NOISE_KINDS,
    NoiseConfig,
    add_noise_arguments,
    noise_config_from_args,
)
from .correlated import (
    COSMOS_CF_PATH,
    correlated_noise,
    correlation_from_pixels,
    cosmos_correlation,
    pad_with_noise,
)
from .propagation import (
    correlation_power,
    cropped_noise_power,
    cross_power,
    noise_field_through_transfer,
    noise_summary,
    output_correlation,
    propagated_noise_power,
    rfft_weights,
)
from .realizations import noise_realizations
from .shaping import (
    symmetrization_shortfall,
    symmetrized_power,
    symmetrizing_noise,
    whitening_noise,
    whitening_shortfall,
)
from .shear_test import cosmos_noise_shear_test, cosmos_noise_shear_validation

__all__ = [
    "NOISE_KINDS",
    "NoiseConfig",
    "add_noise_arguments",
    "noise_config_from_args",
    "noise_realizations",
    "COSMOS_CF_PATH",
    "cosmos_correlation",
    "correlated_noise",
    "correlation_from_pixels",
    "pad_with_noise",
    "correlation_power",
    "cross_power",
    "propagated_noise_power",
    "cropped_noise_power",
    "rfft_weights",
    "output_correlation",
    "noise_summary",
    "whitening_shortfall",
    "whitening_noise",
    "symmetrized_power",
    "symmetrization_shortfall",
    "symmetrizing_noise",
    "noise_field_through_transfer",
    "cosmos_noise_shear_test",
    "cosmos_noise_shear_validation",
]
