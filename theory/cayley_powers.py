"""Batched exact stability decisions: is every eigenvalue of each ``Y_b`` in the open
right half-plane?

For a stack of square matrices ``Y_b`` (real or complex, shape (B, N, N)) this decides,
without computing a spectrum, whether ``ρ(T_b) < 1`` or ``ρ(T_b) > 1`` for the Cayley
transform with a shift s, ``Re s > 0``: ``T = (Y + s̄I)⁻¹ (Y − sI) = I − 2 Re(s) (Y + s̄I)⁻¹``.
It maps an eigenvalue λ of Y to ``μ = (λ − s)/(λ + s̄)``, and
``|λ + s̄|² (|μ|² − 1) = −4 Re(s) Re(λ)``, so for any such s

- every ``Re λ > 0`` (stable) exactly when ``ρ(T) < 1``;
- some ``Re λ < 0`` (unstable) exactly when ``ρ(T) > 1``.

The shift is real, ``σ = SIGMA_FACTOR · ‖Y‖_F / √N``, or, for large trees, aimed at the
mirror image ``−conj(θ)`` of an unstable eigenvalue θ found cheaply
(:func:`driftswarm.theory.tree_elimination.aim`), which
makes that eigenvalue's μ large and the trace test below conclusive without squaring;
the choice of s affects only how fast a draw is decided, never the decision.

Two facts about any N × N matrix X and integer j ≥ 1 decide it from the powers
``T^j``, ``j = 2^k``, computed by k repeated squarings:

- ``ρ(X)^j ≤ ‖X^j‖₂ ≤ ‖X^j‖_F``: ``‖T^j‖_F < e^{−c}`` proves ``ρ(T) < e^{−c/j}``;
- ``|tr X^j| = |Σ μ_i^j| ≤ N ρ(X)^j``: ``|tr T^j| > N e^{c}`` (or the same for
  ``tr T^{2j} = Σ_{il} (T^j)_{il} (T^j)_{li}``, an O(N²) sum) proves ``ρ(T) > e^{c/j}``.

Nothing is taken on trust from floating point, and every decision is about Y itself:

- the computed ``Z ≈ (Y + s̄I)⁻¹`` has the residual ``R = (Y + s̄I) Z − I`` (computed, plus
  a bound on its own rounding); ``(Y + s̄I)⁻¹ = Z (I + R)⁻¹``, so the computed
  ``T̃ = fl(I − 2 Re(s) Z)`` is within ``2 Re(s) ‖Z‖_F ‖R‖_F / (1 − ‖R‖_F)`` (plus the
  rounding of forming it) of the exact ``T``, and that is the error the powers start
  from;
- each squaring ``fl(X X) = X X + E`` with ``‖E‖_F ≤ γ ‖X‖_F²`` (real X: γ =
  :data:`GAMMA_PER_ROW` · (N + 2) · u; complex X, squared by the 3M method from three
  real products: γ = 4 γ_{N+4}, derived in :func:`square_3m`); the bound ``e_k`` on the
  error of the k-th power is carried along,
  ``e_k ≤ e_{k−1} (2 ‖X_{k−1}‖ + e_{k−1}) + γ ‖X_{k−1}‖²``, and subtracted from (or added
  to) every norm and trace a decision rests on (``|tr Δ| ≤ √N ‖Δ‖_F``);
- a decision needs the margin c = :data:`MARGIN` within :data:`MAX_LEVELS` squarings
  (c only covers the rounding of the comparison itself: a proof needs no more than
  ``‖T^j‖_F < 1`` or ``|tr T^j| > N``); the rest (eigenvalues too near the imaginary axis
  for ``2^MAX_LEVELS`` powers to tell, a failed residual, a grown error bound) are
  returned undecided (0), for a dense spectrum to decide.

When Y is the deflation ``M_FF − 1 M_0F`` of a tree-structured M with ``M 1 = 0`` (a
tree's closed loop in complex form), :mod:`driftswarm.theory.tree_elimination` computes
``(M + s̄I)⁻¹`` by Gaussian elimination leaves first instead of a dense O(n³) inversion,
and aims the shift.

Pure numpy: no I/O.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.inexact[Any]]
Int8Array = NDArray[np.int8]

MARGIN = 1e-6
"""c: a decision needs ``‖T^j‖_F < e^{−c}`` or ``|tr T^j| > N e^{c}``, every rounding
bound included. ``ρ(T)^j ≤ ‖T^j‖_F < 1`` (or ``N ρ(T)^j ≥ |tr T^j| > N``) is already a
proof; c only has to exceed the rounding of the few logarithms the comparison adds up,
each at most ~400 in magnitude (a power is rescaled before its norm leaves
``2^±256``), i.e. ~1e-13: a larger c costs squarings (docs: benchmarks)."""

MAX_LEVELS = 20
"""Squarings tried (``j ≤ 2^20``) before a matrix is left undecided."""

MAX_POWER_ERROR = 1e-2
"""Largest relative error bound of a computed power that a decision may rest on."""

GAMMA_PER_ROW = 4.0
"""γ = GAMMA_PER_ROW · (N + 2) · u bounds one real product's rounding, ``‖E‖_F ≤ γ ‖A‖_F
‖B‖_F`` (the textbook bound is ``γ_N = N u / (1 − N u)``), and the rounding of the sums
of N or N² terms below (norms, traces). A complex square is bounded by :func:`gamma_3m`."""

SQUARE_GROUP_ENTRIES = 20_000
""":func:`square_3m` squares ``max(1, SQUARE_GROUP_ENTRIES // N²)`` matrices at a time (2 of
99 × 99, 312 of 8 × 8), so that their three products and four sums stay in cache (the
timings behind the size: docs, benchmarks)."""

SIGMA_FACTOR = 0.5
"""σ = SIGMA_FACTOR · ‖Y‖_F / √N (any σ > 0 is exact; this one needed the fewest
squarings on random draws of the paper's tree and a 100-agent tree)."""

UNIT_ROUNDOFF = float(np.finfo(np.float64).eps) / 2.0

STABLE: int = 1
UNSTABLE: int = -1
UNDECIDED: int = 0


def gamma_real(n: int) -> float:
    return GAMMA_PER_ROW * (n + 2) * UNIT_ROUNDOFF


def gamma_3m(n: int) -> float:
    """γ of one complex N × N square by :func:`square_3m`: ``4 γ_{N+4}``, ``γ_k = k u /
    (1 − k u)`` (derivation in :func:`square_3m`)."""
    k = (n + 4) * UNIT_ROUNDOFF
    return 4.0 * k / (1.0 - k)


def square_3m(re: NDArray[np.float64], im: NDArray[np.float64]
              ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``X²`` for each ``X = A + iB`` of a stack by three real products (the 3M method):
    ``Re X² = A A − B B``, ``Im X² = (A + B)(A + B) − A A − B B``.

    Parameters
    ----------
    re, im : ndarray, shape (B, N, N), float64
        A and B.

    Returns
    -------
    re, im : ndarray, shape (B, N, N), float64
        The computed real and imaginary parts, with ``‖fl(X²) − X²‖_F ≤ 4 γ_{N+4} ‖X‖_F²``
        (:func:`gamma_3m`).

    Notes
    -----
    Three real products cost 6N³ flops against 8N³ for one complex product, but the
    imaginary part is not computed as ``A B + B A`` and its error is bounded by
    ``|A + B| |A + B|``, not by ``|A| |B| + |B| |A|`` (Higham, *Accuracy and Stability of
    Numerical Algorithms*, 2nd ed., §23.2.4: normwise comparable, componentwise larger
    in the imaginary part). The bound used, derived in the standard model
    ``fl(a ∘ b) = (a ∘ b)(1 + δ)``, ``|δ| ≤ u``, with ``γ_k = k u / (1 − k u)``, entrywise
    absolute values and the identities ``γ_j + γ_k + γ_j γ_k ≤ γ_{j+k}``, ``u + γ_k + u γ_k
    ≤ γ_{k+1}`` (Higham, Lemma 3.3):

    - a real product of N × N matrices, in any order of summation, with or without fused
      multiply-adds (as BLAS computes it): ``fl(P Q) = P Q + E``, ``|E| ≤ γ_N |P| |Q|``;
    - ``P̂ = fl(A A) = A A + E₁``, ``Q̂ = fl(B B) = B B + E₂``, ``|E₁| ≤ γ_N |A| |A|``,
      ``|E₂| ≤ γ_N |B| |B|``;
    - real part ``fl(P̂ − Q̂) = (P̂ − Q̂)(1 + δ)``: its error ``E₁ − E₂ + δ (P̂ − Q̂)`` is
      at most ``(γ_N + u (1 + γ_N)) (|A| |A| + |B| |B|) ≤ γ_{N+1} (|A| |A| + |B| |B|)``;
    - ``S = fl(A + B)`` has ``|S − (A + B)| ≤ u |A + B|``, so ``T̂ = fl(S S) = (A + B)(A + B)
      + G`` with ``|G| ≤ ((1 + u)² (1 + γ_N) − 1) |A + B| |A + B| ≤ γ_{N+2} |A + B| |A + B|``;
    - imaginary part ``fl(fl(T̂ − P̂) − Q̂) = (T̂ − P̂)(1 + δ₁)(1 + δ₂) − Q̂ (1 + δ₂)``,
      within ``γ₂ (|T̂| + |P̂| + |Q̂|)`` of ``T̂ − P̂ − Q̂``, which is ``A B + B A + G − E₁ −
      E₂``; with ``|T̂| ≤ (1 + γ_{N+2}) |A + B| |A + B|`` and ``|P̂| ≤ (1 + γ_N) |A| |A|``
      (and Q̂ alike) its error is at most ``γ_{N+4} |A + B| |A + B| + γ_{N+2} (|A| |A| +
      |B| |B|)``;
    - in norm, ``‖ |P| |Q| ‖_F ≤ ‖P‖_F ‖Q‖_F``, ``‖A‖_F² + ‖B‖_F² = ‖X‖_F²`` and
      ``‖A + B‖_F² ≤ 2 ‖X‖_F²``: the real part's error is at most ``γ_{N+1} ‖X‖_F²``, the
      imaginary part's ``(2 γ_{N+4} + γ_{N+2}) ‖X‖_F² ≤ 3 γ_{N+4} ‖X‖_F²``, and the complex
      error ``‖E‖_F ≤ ‖E_re‖_F + ‖E_im‖_F ≤ 4 γ_{N+4} ‖X‖_F²`` (to first order
      ``(4N + 13) u``, against ``(4N + 8) u`` allowed for a complex product before).

    Computed a few matrices at a time (:data:`SQUARE_GROUP_ENTRIES`); the operations on
    each matrix are the same whatever the group, so its result does not depend on the
    stack it is in.
    """
    bsz, size, _ = re.shape
    out_re = np.empty_like(re)
    out_im = np.empty_like(im)
    g = max(1, SQUARE_GROUP_ENTRIES // (size * size))
    s = np.empty((g, size, size))
    p = np.empty((g, size, size))
    q = np.empty((g, size, size))
    for lo in range(0, bsz, g):
        hi = min(lo + g, bsz)
        a, b = re[lo:hi], im[lo:hi]
        sk, pk, qk = s[:hi - lo], p[:hi - lo], q[:hi - lo]
        np.add(a, b, out=sk)
        np.matmul(a, a, out=pk)
        np.matmul(b, b, out=qk)
        oi = out_im[lo:hi]
        np.matmul(sk, sk, out=oi)
        np.subtract(oi, pk, out=oi)
        np.subtract(oi, qk, out=oi)
        np.subtract(pk, qk, out=out_re[lo:hi])
    return out_re, out_im


def frobenius(x: Array) -> NDArray[np.float64]:
    """``‖X_b‖_F`` of each matrix of a stack (shape (B, N, N)), without the complex
    temporaries of ``numpy.linalg.norm``."""
    flat = np.ascontiguousarray(x).reshape(len(x), -1)
    if np.iscomplexobj(flat):
        flat = flat.view(np.float64)
    return np.sqrt(np.vecdot(flat, flat))


def decide_powers(t: Array, err: NDArray[np.float64], max_levels: int = MAX_LEVELS,
                  margin: float = MARGIN) -> Int8Array:
    """Decide ``ρ(T_b) < 1`` or ``> 1`` for each matrix of a stack (module docstring).

    Parameters
    ----------
    t : ndarray, shape (B, N, N), real or complex
        The matrices T (the Cayley transforms).
    err : ndarray, shape (B,)
        A bound on ``‖T_computed − T_exact‖_F`` (absolute).
    max_levels : int
        Squarings tried.
    margin : float
        c (dimensionless).

    Returns
    -------
    ndarray of int8, shape (B,)
        :data:`STABLE` (``ρ < 1``), :data:`UNSTABLE` (``ρ > 1``) or :data:`UNDECIDED`.
    """
    bsz, size, _ = t.shape
    out = np.zeros(bsz, dtype=np.int8)
    cplx = np.iscomplexobj(t)
    gam, gam_sum = (gamma_3m(size) if cplx else gamma_real(size)), gamma_real(size * size)
    log_n, sqrt_n = math.log(size), math.sqrt(size)
    finite = np.isfinite(err)
    act = np.flatnonzero(finite)
    # the power T^j is e^{log_scale} · x: x is T itself until the first squaring, then (if
    # complex) kept as its real and imaginary parts for square_3m
    x = _Power(t if finite.all() else t[act])
    log_scale = np.zeros(len(act))
    f = x.norm()
    with np.errstate(divide="ignore", invalid="ignore"):
        rel = np.asarray(err[act] / f)  # ‖Δx‖_F ≤ rel ‖x‖_F
    for level in range(max_levels + 1):
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            e = rel * f
            log_f = np.log(f)
            usable = np.isfinite(log_f) & (rel <= MAX_POWER_ERROR)
            # ‖T^j‖_F ≤ e^{log_scale} (f + e), f itself computed to (1 + γ)
            stable = usable & (log_scale + log_f + np.log1p(rel) + np.log1p(gam_sum) < -margin)
            # |tr T^j| ≥ e^{log_scale} (|tr x| − √N e − rounding of the sum), likewise for
            # tr T^{2j} = Σ x_il x_li with |tr(x + Δ)² − tr x²| ≤ 2 f e + e²
            low1 = x.abs_trace() - sqrt_n * (e + gam_sum * f)
            unstable = usable & ~stable & (log_scale + np.log(np.maximum(low1, 0.0))
                                           > log_n + margin)
            # |tr x²| ≤ ‖x‖_F²: the O(N²) sum can only decide where that bound allows
            big = usable & ~stable & ~unstable & (2.0 * (log_scale + log_f) > log_n + margin)
            if big.any():
                low2 = (x.abs_trace_square(big)
                        - (2.0 * e[big] * f[big] + e[big] ** 2 + gam_sum * f[big] ** 2))
                unstable[big] = (2.0 * log_scale[big] + np.log(np.maximum(low2, 0.0))
                                 > log_n + margin)
        out[act[stable]] = STABLE
        out[act[unstable]] = UNSTABLE
        keep = usable & ~stable & ~unstable
        if level == max_levels or not keep.any():
            break
        if not keep.all():
            act, f, rel, log_scale = act[keep], f[keep], rel[keep], log_scale[keep]
            x = x.take(keep)
        log_scale = 2.0 * log_scale
        x = x.square()
        f_new = x.norm()
        with np.errstate(divide="ignore", invalid="ignore"):
            # relative to ‖x‖_F², the product's error is ≤ rel (2 + rel) + γ
            rel = (rel * (2.0 + rel) + gam) * (f * f) / f_new
        f = f_new
        # rescale (by a power of two: exact) only where the powers would leave the range
        far = np.abs(np.log2(np.where(f > 0.0, f, 1.0))) > 256.0
        if far.any():
            shift = -np.round(np.log2(f[far]))
            x.scale(far, np.exp2(shift))
            f[far] *= np.exp2(shift)
            log_scale[far] -= shift * math.log(2.0)
    return out


class _Power:
    """A stack of matrices (B, N, N) for :func:`decide_powers`: one array (real or complex),
    or, once squared by :func:`square_3m`, the real and imaginary parts apart."""

    def __init__(self, z: Array | None = None,
                 parts: tuple[NDArray[np.float64], NDArray[np.float64]] | None = None) -> None:
        self.z, self.parts = z, parts

    def norm(self) -> NDArray[np.float64]:
        """``‖X_b‖_F``, shape (B,)."""
        if self.z is not None:
            return frobenius(self.z)
        assert self.parts is not None
        a, b = (p.reshape(len(p), -1) for p in self.parts)
        return np.asarray(np.sqrt(np.vecdot(a, a) + np.vecdot(b, b)))

    def abs_trace(self) -> NDArray[np.float64]:
        """``|tr X_b|``, shape (B,)."""
        if self.z is not None:
            return np.asarray(np.abs(np.trace(self.z, axis1=1, axis2=2)))
        assert self.parts is not None
        re, im = self.parts
        return np.asarray(np.hypot(np.trace(re, axis1=1, axis2=2),
                                   np.trace(im, axis1=1, axis2=2)))

    def abs_trace_square(self, idx: NDArray[np.bool_]) -> NDArray[np.float64]:
        """``|tr X_b²| = |Σ_il x_il x_li|`` of the matrices ``idx``: from parts
        ``Σ a_il a_li − b_il b_li`` and ``2 Σ a_il b_li`` (sums of N² products; the
        rounding :func:`decide_powers` allows, ``γ(N²) ‖X‖_F²``, covers both)."""
        if self.z is not None:
            zb = self.z if idx.all() else self.z[idx]
            return np.asarray(np.abs(np.einsum("bij,bji->b", zb, zb)))
        assert self.parts is not None
        a, b = (p[idx] for p in self.parts)
        return np.asarray(np.hypot(np.einsum("bij,bji->b", a, a) - np.einsum("bij,bji->b", b, b),
                                   2.0 * np.einsum("bij,bji->b", a, b)))

    def take(self, keep: NDArray[np.bool_]) -> _Power:
        """The matrices ``keep`` (a complex stack split into its parts on the way: the
        square follows)."""
        if self.z is not None and np.iscomplexobj(self.z):
            return _Power(parts=(self.z.real[keep], self.z.imag[keep]))
        if self.z is not None:
            return _Power(self.z[keep])
        assert self.parts is not None
        return _Power(parts=(self.parts[0][keep], self.parts[1][keep]))

    def square(self) -> _Power:
        """``X_b²``: a real product for real X, else :func:`square_3m`."""
        if self.z is not None and not np.iscomplexobj(self.z):
            return _Power(self.z @ self.z)
        if self.z is not None:
            re = np.ascontiguousarray(self.z.real)
            im = np.ascontiguousarray(self.z.imag)
        else:
            assert self.parts is not None
            re, im = self.parts
        return _Power(parts=square_3m(re, im))

    def scale(self, idx: NDArray[np.bool_], factor: NDArray[np.float64]) -> None:
        """Multiply the matrices ``idx`` by ``factor`` (powers of two: exact), in place."""
        for arr in ((self.z,) if self.z is not None else self.parts or ()):
            arr[idx] *= factor[:, None, None]


def cayley_dense(y: Array) -> tuple[Array, NDArray[np.float64]]:
    """The Cayley transforms ``T_b = I − 2σ_b (Y_b + σ_b I)⁻¹`` of a stack, with
    ``σ_b = SIGMA_FACTOR · ‖Y_b‖_F / √N``, and a bound on each one's error.

    Parameters
    ----------
    y : ndarray, shape (B, N, N), real or complex

    Returns
    -------
    t : ndarray, shape (B, N, N)
    err : ndarray, shape (B,)
        A bound on ``‖T_b − T_b,exact‖_F`` (:func:`transform_error`); ``inf`` where the
        inversion failed or its residual is too large to bound anything.
    """
    bsz, size, _ = y.shape
    eye = np.eye(size)
    norm_y = frobenius(y)
    sigma = SIGMA_FACTOR * norm_y / math.sqrt(size)
    sigma[sigma == 0.0] = 1.0
    shifted = y + sigma[:, None, None] * eye
    try:
        z = np.linalg.inv(shifted)
    except np.linalg.LinAlgError:
        return np.zeros_like(y), np.full(bsz, np.inf)
    res = shifted @ z
    res[:, np.arange(size), np.arange(size)] -= 1.0
    norm_shift = frobenius(shifted)
    norm_z = frobenius(z)
    norm_r = frobenius(res) + gamma_real(size) * (norm_shift * norm_z + math.sqrt(size))
    return _transform(z, sigma, norm_r)


def transform_error(sigma: NDArray[np.float64], norm_z: NDArray[np.float64],
                     norm_r: NDArray[np.float64], size: int) -> NDArray[np.float64]:
    """A bound on ``‖fl(I − 2σZ) − (I − 2σ (Y + s̄I)⁻¹)‖_F`` (σ = Re s > 0) for a computed
    ``Z`` with ``‖Z‖_F = norm_z`` whose residual ``R = (Y + s̄I) Z − I`` has
    ``‖R‖_F ≤ norm_r``: ``(Y + s̄I)⁻¹ − Z = −Z R (I + R)⁻¹`` gives
    ``2σ ‖Z‖_F ‖R‖_F / (1 − ‖R‖_F)``, and forming ``I − 2σZ`` rounds at most 2u per entry
    of ``|I| + 2σ|Z|``; ``inf`` where ``‖R‖_F ≥ 1/2`` (or anything is not finite)."""
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        err = (2.0 * sigma * norm_z * norm_r / (1.0 - norm_r)
               + 2.0 * UNIT_ROUNDOFF * (math.sqrt(size) + 2.0 * sigma * norm_z))
        good = np.isfinite(err) & (norm_r < 0.5) & (sigma > 0.0)
    return np.where(good, err, np.inf)


def _transform(z: Array, sigma: NDArray[np.float64], norm_r: NDArray[np.float64]
               ) -> tuple[Array, NDArray[np.float64]]:
    """``T = I − 2σZ`` and its error bound (:func:`transform_error`)."""
    size = z.shape[1]
    err = transform_error(sigma, frobenius(z), norm_r, size)
    t = z * (-2.0 * sigma)[:, None, None]
    t[:, np.arange(size), np.arange(size)] += 1.0
    return t, err


def hurwitz_dense(y: Array) -> Int8Array:
    """Decide for each ``Y_b`` (shape (B, N, N)) whether every eigenvalue has ``Re λ > 0``
    (:data:`STABLE`), some has ``Re λ < 0`` (:data:`UNSTABLE`), or leave it
    :data:`UNDECIDED` (module docstring)."""
    t, err = cayley_dense(y)
    return decide_powers(t, err)
