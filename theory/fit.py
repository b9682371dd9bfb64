"""Estimators for recorded trajectories (pure numpy).

Conventions: ``t`` has shape (K,), positions ``P`` shape (K, n, m), edges as index
arrays ``tails``/``heads`` (|E|,).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

SETTLE_DECADES = 8.0
"""The run counts as settled after ``SETTLE_DECADES / σ`` seconds (transient ∝ e^{-σt})."""


def settle_time(slowest_rate: float | None, t_end: float, max_fraction: float = 0.6) -> tuple[float, bool]:
    """When to start the settled tail.

    Returns
    -------
    t_settle : float
        ``min(SETTLE_DECADES / σ, max_fraction · t_end)`` (s).
    settled : bool
        False when the cap binds (the run may be too short to have settled).
    """
    cap = max_fraction * t_end
    if slowest_rate is None or slowest_rate <= 0:
        return cap, False
    ts = SETTLE_DECADES / slowest_rate
    return (ts, True) if ts <= cap else (cap, False)


def fit_velocity(t: FloatArray, positions: FloatArray) -> tuple[FloatArray, float]:
    """Least-squares common velocity of the centroid, ``c(t) = c0 + v t``.

    Parameters
    ----------
    t : ndarray, shape (K,)
    positions : ndarray, shape (K, n, m)

    Returns
    -------
    v : ndarray, shape (m,)
        Units per second.
    rms : float
        RMS residual of the fit (units).
    """
    c = positions.mean(axis=1)
    x = np.stack([np.ones_like(t), t], axis=1)
    coef, *_ = np.linalg.lstsq(x, c, rcond=None)
    resid = c - x @ coef
    return np.asarray(coef[1], dtype=np.float64), float(np.sqrt(np.mean(resid**2)))


BLOCK_BYTES = 1 << 26
"""The estimators over all times (:func:`mean_edge_vectors`, :func:`shape_error`,
:func:`velocity_error`) work through the times a block at a time, at most about this many
bytes of intermediate values each (the results are the same as in one go)."""


def _block(row_values: int) -> int:
    """Times per block when each time holds ``row_values`` float64 intermediates."""
    return max(1, BLOCK_BYTES // (8 * max(1, row_values)))


def edge_vectors(positions: FloatArray, tails: NDArray[np.int64],
                 heads: NDArray[np.int64]) -> FloatArray:
    """``z_k(t) = p_tail(t) - p_head(t)``, shape (K, |E|, m)."""
    z = np.take(np.asarray(positions, dtype=np.float64), tails, axis=1)
    z -= np.take(positions, heads, axis=1)
    return z


def mean_edge_vectors(positions: FloatArray, tails: NDArray[np.int64],
                      heads: NDArray[np.int64]) -> FloatArray:
    """The time mean of :func:`edge_vectors`, shape (|E|, m): the same numbers as
    ``edge_vectors(positions, tails, heads).mean(axis=0)`` (summed in time order), without
    holding every ``z_k(t)`` at once.

    Parameters
    ----------
    positions : ndarray, shape (K, n, m)
    tails, heads : ndarray of int, shape (|E|,)
    """
    K = len(positions)
    if K == 0:
        return edge_vectors(positions, tails, heads).mean(axis=0)
    step = _block(len(tails) * positions.shape[2])
    acc: FloatArray | None = None
    for k0 in range(0, K, step):
        for z in edge_vectors(positions[k0:k0 + step], tails, heads):
            if acc is None:
                acc = z.copy()
            else:
                acc += z
    assert acc is not None
    return np.asarray(acc / K, dtype=np.float64)


def shape_error(positions: FloatArray, tails: NDArray[np.int64], heads: NDArray[np.int64],
                z_tilde: FloatArray) -> FloatArray:
    """``||z(t) - z̃||`` (the paper's Figure 3, right, first signal), shape (K,).

    Parameters
    ----------
    positions : ndarray, shape (K, n, m)
    tails, heads : ndarray of int, shape (|E|,)
    z_tilde : ndarray, shape (|E|, m)
    """
    K = len(positions)
    out = np.empty(K)
    step = _block(2 * z_tilde.size)
    for k0 in range(0, K, step):
        z = edge_vectors(positions[k0:k0 + step], tails, heads)
        z -= z_tilde[None]
        z *= z  # numpy.linalg.norm's sum of squares, in place
        out[k0:k0 + len(z)] = np.sqrt(np.add.reduce(z.reshape(len(z), -1), axis=1))
    return out


def velocity_error(t: FloatArray, positions: FloatArray, v_tilde: FloatArray) -> FloatArray:
    """``||ṗ(t) - 1 ⊗ ṽ||`` with ṗ by forward differences (at ``t[:-1]``), shape (K-1,).

    Parameters
    ----------
    t : ndarray, shape (K,)
    positions : ndarray, shape (K, n, m)
    v_tilde : ndarray, shape (m,)
    """
    if len(t) < 2:
        return np.zeros(0)
    K = len(t) - 1
    out = np.empty(K)
    step = _block(2 * positions[0].size)
    for k0 in range(0, K, step):
        k1 = min(K, k0 + step)
        pdot = np.diff(positions[k0:k1 + 1], axis=0) / np.diff(t[k0:k1 + 1])[:, None, None]
        out[k0:k1] = np.linalg.norm((pdot - v_tilde[None, None, :]).reshape(k1 - k0, -1), axis=1)
    return out


def error_norms(t: FloatArray, positions: FloatArray, tails: NDArray[np.int64],
                heads: NDArray[np.int64], z_tilde: FloatArray,
                v_tilde: FloatArray) -> tuple[FloatArray, FloatArray]:
    """The paper's Figure 3 signals: :func:`shape_error`, shape (K,), and
    :func:`velocity_error`, shape (K-1,)."""
    return shape_error(positions, tails, heads, z_tilde), velocity_error(t, positions, v_tilde)


def convergence_rate(t: FloatArray, err: FloatArray, lo: float = 1e-6,
                     hi: float = 0.3) -> float | None:
    """Exponential decay rate of an error signal (1/s), by a log-linear fit where
    ``lo · e0 < e(t) < hi · e0``; None if too few points."""
    if len(err) < 3 or err[0] <= 0:
        return None
    e0 = float(err[0])
    mask = (err > lo * e0) & (err < hi * e0)
    if mask.sum() < 5:
        return None
    slope = np.polyfit(t[mask], np.log(err[mask]), 1)[0]
    return float(-slope)
