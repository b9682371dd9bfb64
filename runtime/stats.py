"""Summary statistics of a sample (latencies, data ages): one definition for every report.

Pure numpy; imports nothing else of the project.
"""

from __future__ import annotations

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
