"""Field-by-field validation of a scenario file, with precise error locations.

Every problem is a :class:`ScenarioError` naming the file, the dotted field and the fix;
the command line turns it into one line and exit code 2.
"""

from __future__ import annotations

import difflib
import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


class ScenarioError(ValueError):
    """A scenario file is invalid.

    Parameters
    ----------
    path : str
        The file.
    field : str
        Dotted field name, e.g. ``agents[3].sensor.scale``.
    message : str
        What is wrong and how to fix it.
    """

    def __init__(self, path: str, field: str, message: str) -> None:
        self.path, self.field, self.message = path, field, message
        super().__init__(f"{path}: {field}: {message}")


def suggest(key: str, allowed: tuple[str, ...]) -> str:
    close = difflib.get_close_matches(key, allowed, n=1, cutoff=0.6)
    if close:
        return f"unknown key '{key}': did you mean '{close[0]}'?"
    return f"unknown key '{key}': allowed keys are {', '.join(allowed)}"


class Reader:
    """Reads one file's fields; every ``fail`` names the file and the field."""

    def __init__(self, path: str) -> None:
        self.path = path

    def fail(self, fld: str, msg: str) -> ScenarioError:
        return ScenarioError(self.path, fld, msg)

    def table(self, obj: Any, fld: str, allowed: tuple[str, ...]) -> dict[str, Any]:
        if not isinstance(obj, dict):
            raise self.fail(fld, f"must be a table, got {type(obj).__name__}")
        for key in obj:
            if key not in allowed:
                raise self.fail(f"{fld}.{key}" if fld else key, suggest(key, allowed))
        return obj

    def number(self, obj: Any, fld: str, *, positive: bool = False, nonneg: bool = False) -> float:
        if isinstance(obj, bool) or not isinstance(obj, int | float):
            raise self.fail(fld, f"must be a number, got {obj!r}")
        val = float(obj)
        if not math.isfinite(val):
            raise self.fail(fld, f"must be finite, got {obj!r}")
        if positive and val <= 0:
            raise self.fail(fld, f"must be > 0, got {obj!r}")
        if nonneg and val < 0:
            raise self.fail(fld, f"must be >= 0, got {obj!r}")
        return val

    def integer(self, obj: Any, fld: str, *, minimum: int | None = None) -> int:
        if isinstance(obj, bool) or not isinstance(obj, int):
            raise self.fail(fld, f"must be an integer, got {obj!r}")
        if minimum is not None and obj < minimum:
            raise self.fail(fld, f"must be >= {minimum}, got {obj!r}")
        return int(obj)

    def vector(self, obj: Any, fld: str, length: int) -> FloatArray:
        if type(obj) is list and len(obj) == length and all(
                type(v) is float or type(v) is int for v in obj):
            arr = np.array(obj, dtype=np.float64)
            if np.all(np.isfinite(arr)):
                return arr  # fast path; anything else gets the precise message below
        if not isinstance(obj, list):
            raise self.fail(fld, f"must be a list of {length} numbers, got {obj!r}")
        if len(obj) != length:
            raise self.fail(fld, f"must have {length} numbers (dim = {length}), got {len(obj)}")
        return np.array([self.number(v, f"{fld}[{i}]") for i, v in enumerate(obj)])
