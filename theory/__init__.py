"""The theory engine: pure numpy/scipy mathematics of displacement-consensus formations.

It does no I/O and imports no bus, serializer, recording, viewer or plotting library.
Conventions: agents are indexed in scenario order; stacked vectors are agent-major,
``p = [p_1; ...; p_n]`` with ``p_i`` in R^m and ``X̄ = X ⊗ I_m``; edge ``k = (tail, head)``
has ``B[tail, k] = +1``, ``B[head, k] = -1`` and ``z_k = p_tail - p_head``; agent i's
sensor measures ``D_i (p_i - p_j)`` with ``D_i = a_i R_i``, ``a_i > 0``, ``R_i ∈ SO(m)``.
"""

if __name__ != "driftswarm.theory":  # the folder imported by its own name
    raise ImportError(f"import driftswarm.theory.<module>, not {__name__}.<module>: the folder "
                      "theory/ is the package driftswarm.theory (pip install -e .)")
