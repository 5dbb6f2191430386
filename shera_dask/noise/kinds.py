"""The names of the noise models and of their options: what the :mod:`shera_dask.noise` package draws.

The run configuration's ``noise:`` section (:class:`shera_dask.config.NoiseConfig`) accepts these
values; a new noise model adds its kind here and its draw in
:func:`shera_dask.noise.noise_realizations`.
"""

from __future__ import annotations

#: the noise models of ``noise.kind`` (each drawn by :func:`shera_dask.noise.noise_realizations`)
NOISE_KINDS = ("none", "white", "sky", "poisson")
#: ``noise.on_shortfall``: what whitening / symmetrization does where the requested level is too low
SHORTFALL_ACTIONS = ("raise", "flag")
#: ``noise.padding``: how input stamps are padded to the kernel's input size
PADDING_KINDS = ("zero", "noise")
#: ``noise.correlation``: where the input noise correlation function comes from
CORRELATION_KINDS = ("cosmos", "estimate")
#: the noise keys that may vary per galaxy (a distribution or a catalogue column), in their draw slots
NOISE_LEVEL_KEYS = ("variance", "sky")
