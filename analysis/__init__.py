"""Theory engine: pure numpy/scipy mathematics of displacement-consensus formations.

No module in this package imports a bus, a serializer or a viewer. Conventions are those
of ``shared/THEORY.md``: agent-major stacking, edge ``k = (tail, head)`` with
``B[tail, k] = +1``, ``B[head, k] = -1`` and ``z_k = p_tail - p_head``.
"""
