"""Summary statistics of a sample (latencies, data ages): one definition for every report.

Pure numpy; imports nothing else of the project.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike


def summarize(values: ArrayLike) -> dict[str, float | int]:
    """Count, mean, median, 99th percentile and maximum of a sample.

    Percentiles are numpy's default (linear interpolation between the two nearest order
    statistics): ``p50`` is ``numpy.median``, ``p99`` is ``numpy.quantile(x, 0.99)``.

    Parameters
    ----------
    values : array_like of float
        The sample, of any shape (flattened). It is not modified.

    Returns
    -------
    dict
        ``{"count": int, "mean": float, "p50": float, "p99": float, "max": float}``, in
        that order; just ``{"count": 0}`` for an empty sample.

    Examples
    --------
    >>> summarize(range(101))
    {'count': 101, 'mean': 50.0, 'p50': 50.0, 'p99': 99.0, 'max': 100.0}
    >>> summarize([])
    {'count': 0}
    """
    x = np.asarray(values, dtype=np.float64).ravel()
    if x.size == 0:
        return {"count": 0}
    return {"count": int(x.size), "mean": float(np.mean(x)), "p50": float(np.median(x)),
            "p99": float(np.quantile(x, 0.99)), "max": float(np.max(x))}


def summarize_by(groups: ArrayLike, n_groups: int, *columns: ArrayLike,
                 piece_rows: int = 1 << 23) -> list[list[dict[str, float | int]]]:
    """:func:`summarize` of each column's values group by group, exactly as ``summarize``
    of each group's values in their order would give.

    The rows are put in group order (stably, so each group keeps its order) a few groups
    at a time, at most about ``piece_rows`` rows at once beside the inputs; each group's
    summary then takes one partition of its values.

    Parameters
    ----------
    groups : array_like of int, shape (N,)
        The group of each row, in ``0 … n_groups - 1``.
    n_groups : int
    *columns : array_like of float, shape (N,)
        The values; one summary list per column.
    piece_rows : int
        Rows sorted at once (a group with more is taken whole).

    Returns
    -------
    list of list of dict
        ``out[c][g]`` is ``summarize`` of column c's values in group g (``{"count": 0}``
        for an empty group).

    Examples
    --------
    >>> by_group = summarize_by([1, 0, 1], 3, [1.0, 2.0, 3.0])[0]
    >>> by_group[1]
    {'count': 2, 'mean': 2.0, 'p50': 2.0, 'p99': 2.98, 'max': 3.0}
    >>> [s["count"] for s in by_group]
    [1, 2, 0]
    """
    g = np.asarray(groups).ravel()
    cols = [np.asarray(c, dtype=np.float64).ravel() for c in columns]
    if any(len(c) != len(g) for c in cols):
        raise ValueError("every column needs one value per row of groups")
    counts = np.bincount(g, minlength=n_groups) if len(g) else np.zeros(n_groups, np.int64)
    ends = np.cumsum(counts)
    out: list[list[dict[str, float | int]]] = [[] for _ in cols]
    lo = 0
    while lo < n_groups:
        base = int(ends[lo - 1]) if lo else 0
        hi = max(lo + 1, int(np.searchsorted(ends, base + piece_rows, side="right")))
        hi = min(hi, n_groups)
        if lo == 0 and hi == n_groups:
            sel = np.argsort(g, kind="stable")
        else:
            inside = np.flatnonzero((g >= lo) & (g < hi))
            sel = inside[np.argsort(g[inside], kind="stable")]
        cuts = (ends[lo:hi - 1] - base).tolist()
        for c, col in enumerate(cols):
            for part in np.split(col[sel], cuts):
                out[c].append(_summarize_own(part))
        lo = hi
    return out


def _summarize_own(x: np.ndarray) -> dict[str, float | int]:
    """:func:`summarize` of a float64 array that may be reordered, the same numbers by one
    partition: numpy's mean (its sum over ``x`` in order, over the count), median (the
    middle value, or the mean of the two middle ones) and linear-interpolation quantile
    (``q (n - 1)``, numpy's ``_lerp`` of its two neighbours), and the largest value."""
    n = len(x)
    if n == 0:
        return {"count": 0}
    if np.isnan(x).any():
        return summarize(x)
    mean = float(np.add.reduce(x) / n)
    v = float(n - 1) * 0.99
    lo_q = math.floor(v)
    hi_q = lo_q + 1
    gamma = v - lo_q
    if v >= n - 1:
        lo_q = hi_q = n - 1
        gamma = v + 1.0  # numpy takes the last value with gamma = v - (-1)
    half = n // 2
    x.partition(sorted({half - 1 if n % 2 == 0 and half else half, half, lo_q, hi_q, n - 1}))
    p50 = float((x[half - 1] + x[half]) / 2) if n % 2 == 0 else float(x[half])
    a, b = x[lo_q], x[hi_q]
    diff = b - a
    p99 = float(b - diff * (1 - gamma)) if gamma >= 0.5 else float(a + diff * gamma)
    return {"count": n, "mean": mean, "p50": p50, "p99": p99, "max": float(x[n - 1])}
