"""Sensor distortion ``D_i = a_i R_i`` (paper eq. sfactor).

Agent ``i`` measures every relative position as ``a_i R_i (p_j - p_i)``. In 2D the
misalignment is an angle ``r`` in radians, counter-clockwise positive,
``R = [[cos r, -sin r], [sin r, cos r]]``. In 3D it is a rotation vector (axis × angle,
radians), turned into a matrix with Rodrigues' formula. In 1D ``SO(1) = {1}``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:
    import scipy.sparse as sp

FloatArray = NDArray[np.float64]


def rotation_matrix(rotation: float | Sequence[float] | NDArray[np.float64], m: int) -> FloatArray:
    """Rotation matrix in ``SO(m)``.

    Parameters
    ----------
    rotation : float or array_like
        ``m == 1``: must be 0. ``m == 2``: an angle in radians. ``m == 3``: a rotation
        vector of length 3 (radians). Other ``m``: an ``m × m`` orthogonal matrix with
        determinant +1, or 0 for the identity.
    m : int
        Dimension.

    Returns
    -------
    ndarray, shape (m, m)
    """
    r = np.asarray(rotation, dtype=np.float64)
    if m == 2:
        if r.size != 1:
            raise ValueError("a 2D rotation is one angle in radians")
        c, s = np.cos(float(r.reshape(-1)[0])), np.sin(float(r.reshape(-1)[0]))
        return np.array([[c, -s], [s, c]])
    if m == 3:
        if r.size == 1 and float(r.reshape(-1)[0]) == 0.0:
            return np.eye(3)
        if r.shape != (3,):
            raise ValueError("a 3D rotation is a rotation vector [rx, ry, rz] in radians")
        theta = float(np.linalg.norm(r))
        if theta == 0.0:
            return np.eye(3)
        k = r / theta
        kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
        return np.eye(3) + np.sin(theta) * kx + (1.0 - np.cos(theta)) * (kx @ kx)
    if r.size == 1 and float(r.reshape(-1)[0]) == 0.0:
        return np.eye(m)
    if m == 1:
        raise ValueError("in 1D the only rotation is 0")
    if r.shape != (m, m) or not np.allclose(r @ r.T, np.eye(m), atol=1e-9):
        raise ValueError(f"a rotation in {m}D is an orthogonal {m}x{m} matrix")
    if np.linalg.det(r) < 0:
        raise ValueError("a rotation matrix must have determinant +1")
    return r.copy()


def rotation_angle(rmat: NDArray[np.float64]) -> float:
    """Angle of rotation ``θ ∈ [0, π]`` of an orthogonal matrix (largest principal angle).

    For 2D and 3D this is the usual rotation angle; for any ``m`` it is the largest
    argument among the eigenvalues of ``R``, which is what bounds ``Re(yᴴ R y)`` below by
    ``cos θ · |y|²``.
    """
    if rmat.shape == (1, 1):
        return 0.0
    ev = np.linalg.eigvals(rmat)
    return float(np.max(np.abs(np.angle(ev))))


def sensor_blocks(
    scales: NDArray[np.float64], rotations: Sequence[NDArray[np.float64]] | NDArray[np.float64]
) -> FloatArray:
    """Per-agent distortion blocks ``D_i = a_i R_i``.

    Parameters
    ----------
    scales : ndarray, shape (n,)
        ``a_i > 0``.
    rotations : sequence of n arrays of shape (m, m)

    Returns
    -------
    ndarray, shape (n, m, m)
    """
    a = np.asarray(scales, dtype=np.float64)
    r = np.asarray(rotations, dtype=np.float64)
    return a[:, None, None] * r


def block_diag(blocks: NDArray[np.float64]) -> sp.csr_matrix:
    """``blockdiag(D_1, ..., D_n)`` as a CSR matrix of shape (n·m, n·m).

    Parameters
    ----------
    blocks : ndarray, shape (n, m, m)
    """
    import scipy.sparse as sp

    n, m, _ = blocks.shape
    return sp.csr_matrix(sp.bsr_matrix((blocks, np.arange(n), np.arange(n + 1)), shape=(n * m, n * m)))
