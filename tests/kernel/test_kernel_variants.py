"""The kernel's Jacobians and the quarter-turn symmetries between variants (shera_dask.kernel.variants)."""

import numpy as np
import pytest

from shera_dask import kernel
from shera_dask.fourier import dtft
from shera_dask.kernel import variants

from kernel_reference import direct_dtft


def test_jacobians_shear_and_rotation_conventions():
    g = (0.03, -0.04)
    jac = kernel.jacobians([g], [0.0, 90.0, 30.0])
    assert jac.shape == (1, 3, 2, 2)
    # pure shear is symmetric, area preserving, and maps x to (1 - g1) x - g2 y, scaled
    s = jac[0, 0]
    norm = 1 / np.sqrt(1 - g[0] ** 2 - g[1] ** 2)
    np.testing.assert_allclose(s, norm * np.array([[1 - g[0], -g[1]], [-g[1], 1 + g[0]]]), rtol=0, atol=1e-15)
    np.testing.assert_allclose(np.linalg.det(jac[0]), 1.0, rtol=1e-14)
    # 90 degrees is exact: R(-90) has exact zeros and ones
    rot90 = kernel.jacobians([(0, 0)], [90.0])[0, 0]
    assert np.array_equal(rot90, np.array([[0.0, 1.0], [-1.0, 0.0]]))
    # rotating the galaxy counter-clockwise by 90 deg: observed (0, 1) comes from intrinsic (1, 0)
    assert np.array_equal(rot90 @ np.array([0.0, 1.0]), np.array([1.0, 0.0]))
    # convergence scales the whole map
    np.testing.assert_allclose(kernel.jacobians([g], [0.0], kappa=0.1)[0, 0], 0.9 * s, rtol=1e-15)


@pytest.mark.parametrize("bad", [[(0.7, 0.8)], [(np.nan, 0.0)], [0.1, 0.2, 0.3]])
def test_jacobians_reject_bad_shears(bad):
    from shera_dask.errors import InputError

    with pytest.raises(InputError):
        kernel.jacobians(bad, [0.0])


def test_quarter_turn_classes_and_turned_stamps():
    jac = kernel.jacobians([(0.02, 0.01), (0.0, -0.03)], [0.0, 90.0, 180.0, 33.0]).reshape(-1, 2, 2)
    reps, rep_of, turns = kernel.quarter_turn_classes(jac)
    assert len(reps) == 4  # two shears x (0 and 33 degrees); 90 and 180 are turns of the 0-degree ones
    np.testing.assert_array_equal(turns.reshape(2, 4), [[0, 1, 2, 0], [0, 1, 2, 0]])
    for v in range(len(jac)):
        np.testing.assert_array_equal(jac[v], np.linalg.matrix_power(variants._QUARTER_TURNS[3], turns[v])
                                      @ jac[reps[rep_of[v]]])
    rng = np.random.default_rng(2)
    stamp = rng.normal(size=(6, 9))
    q = rng.uniform(-1, 1, (2, 30))
    for t in range(4):
        turned = kernel.quarter_turned(stamp, t)
        assert t == 0 or (turned.shape[0] % 2 == 1 and turned.shape[1] % 2 == 1)
        # turning the stamp by 90 t turns its transform: DTFT_t(q) = DTFT(R(-90 t) q)
        rq = np.linalg.matrix_power(variants._QUARTER_TURNS[3], t) @ q
        np.testing.assert_allclose(dtft(turned, *q), direct_dtft(stamp, rq[0], rq[1]), atol=1e-9)


def test_rotation_classes_pair_opposite_shears_through_turned_frequencies():
    from shera_dask.config import default_shears

    jac = kernel.jacobians(default_shears(), [0.0, 90.0]).reshape(-1, 2, 2)
    reps, rep_of, turns, frame = kernel.rotation_classes(jac)
    assert len(reps) == 7  # 14 shears in +/- pairs x 2 rotations
    qt = variants._QUARTER_TURNS
    for v in range(len(jac)):
        np.testing.assert_allclose(qt[turns[v]] @ jac[v] @ qt[frame[v]].T, jac[reps[rep_of[v]]], atol=1e-12)
    # without 90-degree partners nothing is grouped
    assert len(kernel.rotation_classes(kernel.jacobians([(0.02, 0.01), (0.03, 0.0)], [0.0, 33.0]).reshape(-1, 2, 2))[0]) == 4


def test_frame_turn_lookup_finds_turned_frequencies_or_refuses():
    k = np.array([[u, v] for u in range(0, 4) for v in range(-3, 4) if u > 0 or v >= 0])  # a half plane
    lookup = variants.frame_turn_lookup(k, [0, 1, 2, 3])
    for s, (index, conj) in lookup.items():
        turned = k @ variants._QUARTER_TURNS[s].astype(int).T
        np.testing.assert_array_equal(np.where(conj[:, None], -k[index], k[index]), turned)
    assert variants.frame_turn_lookup(k[k[:, 1] < 3], [1]) is None  # not closed under the turn
    assert variants.frame_turn_lookup(k[k[:, 1] < 3], [0]) is not None
