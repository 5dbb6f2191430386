"""The propagated noise samples shared by the propagation and shaping tests (computed once per session)."""

import pytest
from propagated_noise import gaussian_correlation, propagate


@pytest.fixture(scope="session")
def propagated():
    # 500 realisations: the 5% amplitude control is rejected with chi^2 >= 105 against an acceptance
    # of 47.7 (measured; at 200 realisations the weakest variant reached only 49)
    return propagate(R=500)


@pytest.fixture(scope="session")
def propagated_anisotropic():
    """Noise whose spectrum falls steeply inside the pass band (Gaussian correlation, sigma 4 input
    pixels): the sheared kernels make its output power strongly anisotropic.  500 realisations."""
    return propagate(R=500, xi=gaussian_correlation(4.0, half=30), M=24, n=140)
