"""Noise: survey noise models, seeded realisations, and the COSMOS correlated noise.

Paper sections 6.4 (the input's correlated noise), 8.5 (its shear) and 10 (the
survey noise).  One module per concept:

* :mod:`~shera_dask.noise.kinds`: the noise models' names (:data:`NOISE_KINDS`) and those of
  their options; the run configuration's ``noise:`` section that chooses among them is
  :class:`shera_dask.config.NoiseConfig`;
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
  :func:`symmetrizing_noise`).

The paper's section 8.5 test of this noise is :mod:`shera_dask.validation.noise_shear`'s.

A new noise model touches this package -- its kind in :mod:`~shera_dask.noise.kinds` and its
draw in :func:`~shera_dask.noise.realizations.noise_realizations` -- and the configuration
schema (its keys and checks in :class:`shera_dask.config.NoiseConfig`) only; docs/interfaces.md
shows a worked example.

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

# each submodule's __all__ is its public interface; the package exports their union
from . import correlated, propagation, realizations, shaping
from .correlated import *  # noqa: F403
from .kinds import NOISE_KINDS
from .propagation import *  # noqa: F403
from .realizations import *  # noqa: F403
from .shaping import *  # noqa: F403

__all__ = ["NOISE_KINDS", *realizations.__all__, *correlated.__all__, *propagation.__all__, *shaping.__all__]
