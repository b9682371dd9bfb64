"""The agent's control law equals the displacement-consensus formula
``u_i = -Σ ω_ij (ẑ_ij - z*_ij) + Σ κμ_ij ẑ_ij`` with ``ẑ_ij = D_i (p_i - p_j) + b_i``,
term by term."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from driftswarm.theory.local import LocalLaw, displacement_consensus, sense


@st.composite
def laws(draw: st.DrawFn) -> tuple[LocalLaw, np.ndarray, np.ndarray]:
    m = draw(st.integers(1, 3))
    d = draw(st.integers(0, 5))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    law = LocalLaw(agent=1, index=0, neighbours=tuple(range(1, d + 1)),
                   zstar=rng.normal(size=(d, m)), weights=rng.uniform(0.1, 3.0, d),
                   kappa_mu=rng.normal(size=(d, m, m)), rotation=rng.normal(size=(m, m)),
                   scale=float(rng.uniform(0.5, 2.0)),
                   bias=rng.normal(size=m))
    return law, rng.normal(size=m), rng.normal(size=(d, m))


def reference(law: LocalLaw, own: np.ndarray, others: np.ndarray) -> np.ndarray:
    """``u_i = -Σ ω_ij (ẑ_ij - z*_ij) + Σ κμ_ij ẑ_ij``, ``ẑ_ij = D_i (p_i - p_j) + b_i``,
    written out one neighbour at a time."""
    u = np.zeros(own.shape[0])
    for c in range(len(law.neighbours)):
        zhat = law.sensor @ (own - others[c]) + law.bias
        u += -law.weights[c] * (zhat - law.zstar[c]) + law.kappa_mu[c] @ zhat
    return u


@given(laws())
@settings(max_examples=200, deadline=None)
def test_law_matches_the_formula(case: tuple[LocalLaw, np.ndarray, np.ndarray]) -> None:
    law, own, others = case
    u = displacement_consensus(law, sense(law, own, others))
    assert u.shape == own.shape
    np.testing.assert_allclose(u, reference(law, own, others), rtol=1e-12, atol=1e-12)
    if law.neighbours:  # a one-way dropout: the law of the remaining neighbours
        fewer = law.without(law.neighbours[0])
        np.testing.assert_allclose(displacement_consensus(fewer, sense(fewer, own, others[1:])),
                                   reference(fewer, own, others[1:]), rtol=1e-12, atol=1e-12)
