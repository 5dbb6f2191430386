"""The kernel's variants: lensing Jacobians and the quarter-turn symmetries between them.

* :func:`jacobians` -- the observed -> intrinsic coordinate maps ``A`` of every
  shear x rotation pair (cached per shears, rotations and convergence).
* :func:`rotation_classes`, :func:`quarter_turn_classes` -- variants related
  by quarter turns of the galaxy and of the sky frame, which share their
  Fourier evaluations; :func:`frame_turn_lookup` finds the turned output
  frequencies among the evaluated ones.
* :func:`quarter_turned` -- a stamp turned by an exact permutation of its pixels.
"""

from __future__ import annotations

import functools

import numpy as np

from ..errors import InputError

#: Jacobians equal to this many decimals share their Fourier evaluations in `rotation_classes`
#: (a difference of 1e-12 in a shear moves the image by far less than the NUFFT tolerance)
JACOBIAN_MATCH_DECIMALS = 12


def jacobians(shears, rotations=(0.0,), kappa: float = 0.0) -> np.ndarray:
    """Observed -> intrinsic coordinate maps for every shear x rotation pair (see :func:`_jacobians`).

    The result for the same shears, rotations and convergence is computed once (a loop over
    galaxies repeats them); each call gets its own copy.
    """
    g = np.asarray(shears, float)
    r = np.asarray(rotations, float)
    return _cached_jacobians(g.tobytes(), g.shape, r.tobytes(), r.shape, float(kappa)).copy()


@functools.lru_cache(maxsize=32)
def _cached_jacobians(g_bytes, g_shape, r_bytes, r_shape, kappa):
    g = np.frombuffer(g_bytes, float).reshape(g_shape)
    r = np.frombuffer(r_bytes, float).reshape(r_shape)
    return _jacobians(g, r, kappa)


def _jacobians(shears, rotations=(0.0,), kappa: float = 0.0) -> np.ndarray:
    """Observed -> intrinsic coordinate maps for every shear x rotation pair.

    The intrinsic galaxy is first rotated counter-clockwise by each angle,
    then sheared (area-preserving form of the lensing Jacobian, paper eq. E:jacobian; docs/interfaces.md "Conventions") and magnified
    by ``mu = 1 / (1 - kappa)^2`` (``S(g)`` has unit determinant):
    ``x_i = A x_o`` with ``A = (1 - kappa) R(-theta) S(g)``.

    Parameters
    ----------
    shears : array_like (S, 2)
        Reduced shears (g1, g2), |g| < 1.
    rotations : array_like (R,)
        Rotation angles in degrees, counter-clockwise.  Multiples of 90 are
        made exact (no rounding error in cos/sin).
    kappa : float
        Convergence; 0 for a pure, area-preserving shear.

    Returns
    -------
    ndarray (S, R, 2, 2)
        ``A[s, r]`` acting on column vectors (x, y).
    """
    g = np.atleast_2d(np.asarray(shears, float))
    if g.ndim != 2 or g.shape[-1] != 2:
        raise InputError(f"shears must be a sequence of (g1, g2) pairs, got shape {np.shape(shears)}")
    gsq = np.sum(g**2, axis=-1)
    if np.any(gsq >= 1.0) or not np.all(np.isfinite(g)):
        raise InputError("every shear must be finite with |g| < 1")
    theta = np.deg2rad(np.atleast_1d(np.asarray(rotations, float)))
    if theta.ndim != 1 or not np.all(np.isfinite(theta)):
        raise InputError("rotations must be a 1-D sequence of finite angles in degrees")
    cos, sin = np.cos(theta), np.sin(theta)
    quarter = np.isclose(np.remainder(np.rad2deg(theta), 90.0), 0.0, atol=1e-12)
    cos = np.where(quarter, np.round(cos), cos)
    sin = np.where(quarter, np.round(sin), sin)
    norm = 1.0 / np.sqrt(1.0 - gsq)
    shear = np.empty(g.shape[:1] + (2, 2))
    shear[:, 0, 0] = (1.0 - g[:, 0]) * norm
    shear[:, 0, 1] = -g[:, 1] * norm
    shear[:, 1, 0] = -g[:, 1] * norm
    shear[:, 1, 1] = (1.0 + g[:, 0]) * norm
    # R(-theta): rotating the galaxy counter-clockwise maps an observed point back clockwise
    rot = np.empty(theta.shape + (2, 2))
    rot[:, 0, 0] = cos
    rot[:, 0, 1] = sin
    rot[:, 1, 0] = -sin
    rot[:, 1, 1] = cos
    return (1.0 - kappa) * np.einsum("rij,sjk->srik", rot, shear)


_QUARTER_TURNS = np.array([[[1, 0], [0, 1]], [[0, -1], [1, 0]], [[-1, 0], [0, -1]], [[0, 1], [-1, 0]]], float)


def quarter_turn_classes(jac: np.ndarray):
    """Group Jacobians that differ only by a counter-clockwise quarter turn of the galaxy.

    Variant v with ``A_v = R(-90 t) A_u`` is variant u applied to the galaxy
    (and its PSF) turned by ``90 t`` degrees, which is an exact permutation of
    the stamp's pixels: :func:`rotation_classes` without turns of the frame.

    Returns
    -------
    reps, rep_of, turns : ndarray
        As for :func:`rotation_classes`.
    """
    return rotation_classes(jac, frame_turns=False)[:3]


def rotation_classes(jac: np.ndarray, *, frame_turns: bool = True):
    """Group Jacobians that differ by quarter turns of the galaxy *and* of the sky frame.

    If ``QT[t] A_v QT[s]^T = A_u`` (``QT[t]`` the counter-clockwise turn by
    ``90 t`` degrees; equal to :data:`JACOBIAN_MATCH_DECIMALS` decimals), then
    ``q_v(k) = QT[t]^T q_u(QT[s] k)``:
    variant v is variant u of the galaxy (and PSF) turned by ``90 t`` degrees,
    read at the output frequencies turned by ``90 s`` degrees -- a permutation
    of the same square frequency grid.  A shear and its opposite are related
    this way (``R(90) S(g) R(-90) = S(-g)``), so the 14 default shears x
    rotations 0/90 need 7 sets of frequencies instead of 14.  Pure turns of
    the galaxy (``s = 0``, as in :func:`quarter_turn_classes`) are preferred.

    Parameters
    ----------
    jac : ndarray (V, 2, 2)
    frame_turns : bool
        False: group by turns of the galaxy only (``s = 0``).

    Returns
    -------
    reps : ndarray (U,) of int
        Indices of the representative Jacobians.
    rep_of : ndarray (V,) of int
        For each variant, the position in ``reps`` of its representative.
    turns : ndarray (V,) of int
        Quarter turns ``t`` (0..3) of the input stamps.
    frame_turns : ndarray (V,) of int
        Quarter turns ``s`` (0..3) of the output frequencies.
    """
    jac = np.asarray(jac, float)
    # candidates[v, s, t] = QT[t] A_v QT[s]^T; s = 0 first, so that pure turns of the galaxy win.
    # Matrices equal to 1e-12 (in keys rounded to 12 decimals, without negative zeros) are the same:
    # e.g. shears (g1, g2) and (-g1, -g2) written as separately rounded decimals
    candidates = np.round(np.einsum("tij,vjk,slk->vstil", _QUARTER_TURNS, jac, _QUARTER_TURNS),
                          JACOBIAN_MATCH_DECIMALS) + 0.0
    reps, keys = [], {}
    rep_of, turns, frame_of = (np.zeros(len(jac), int) for _ in range(3))
    for v in range(len(jac)):
        for s in range(4 if frame_turns else 1):
            for t in range(4):
                u = keys.get(candidates[v, s, t].tobytes())
                if u is not None:
                    rep_of[v], turns[v], frame_of[v] = u, t, s
                    break
            else:
                continue
            break
        else:
            keys[candidates[v, 0, 0].tobytes()] = len(reps)
            rep_of[v] = len(reps)
            reps.append(v)
    return np.array(reps, int), rep_of, turns, frame_of


def frame_turn_lookup(k_int: np.ndarray, frame_turns):
    """For each frame turn s: where ``QT[s] k`` is among the evaluated frequencies ``k_int``.

    A real stamp's DTFT obeys ``F(-q) = conj F(q)``, so ``QT[s] k`` may also be
    found as ``-k'``.  Returns ``{s: (index (P,), conjugate (P,) bool)}``, or
    None if some turned frequency is not evaluated at all (a target PSF whose
    ``|G_T|`` lacks the 90-degree symmetry).
    """
    k_int = np.asarray(k_int, np.int64)
    span = 2 * int(np.abs(k_int).max(initial=0)) + 3

    def encode(kk):
        return kk[:, 0] * span + kk[:, 1]
    keys = encode(k_int)
    order = np.argsort(keys, kind="stable")
    sorted_keys = keys[order]

    def find(query):
        pos = np.minimum(np.searchsorted(sorted_keys, query), len(sorted_keys) - 1)
        return order[pos], sorted_keys[pos] == query

    out = {}
    for s in sorted(set(int(x) for x in frame_turns)):
        turned = k_int @ _QUARTER_TURNS[s].astype(np.int64).T
        index, found = find(encode(turned))
        neg_index, neg_found = find(encode(-turned))
        if not np.all(found | neg_found):
            return None
        out[s] = (np.where(found, index, neg_index), ~found)
    return out


def quarter_turned(stamp: np.ndarray, turns: int) -> np.ndarray:
    """The stamp turned counter-clockwise (x right, y up) by ``90 * turns`` degrees about its centre pixel.

    Even sides are first padded with one zero row/column at the far end, so
    that the centre pixel (index n//2) is the symmetry centre of the array;
    zero padding leaves the stamp's DTFT unchanged.
    """
    turns %= 4
    if turns == 0:
        return stamp
    ny, nx = stamp.shape
    # odd sides, then a square with the centre kept (rectangular stamps turn into their transpose shape)
    n = max(ny + 1 - ny % 2, nx + 1 - nx % 2)
    sq = np.zeros((n, n), stamp.dtype)
    y0, x0 = n // 2 - ny // 2, n // 2 - nx // 2
    sq[y0:y0 + ny, x0:x0 + nx] = stamp
    return np.rot90(sq, k=-turns)

