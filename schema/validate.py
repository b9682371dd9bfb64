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

from driftswarm.schema.fields import Key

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
    """The message for an unknown key: the closest allowed key, else the whole list.

    Parameters
    ----------
    key : str
        The key that is not allowed.
    allowed : tuple of str
        The keys that are.

    Returns
    -------
    str
        ``unknown key 'K': did you mean 'X'?`` when an allowed key is close enough
        (``difflib`` ratio >= 0.6), else ``unknown key 'K': allowed keys are A, B, ...``.
    """
    close = difflib.get_close_matches(key, allowed, n=1, cutoff=0.6)
    if close:
        return f"unknown key '{key}': did you mean '{close[0]}'?"
    return f"unknown key '{key}': allowed keys are {', '.join(allowed)}"


class Reader:
    """Reads one file's fields; every ``fail`` names the file and the field.

    Parameters
    ----------
    path : str
        The file, as it appears in every error.
    """

    def __init__(self, path: str) -> None:
        self.path = path

    def fail(self, fld: str, msg: str) -> ScenarioError:
        """The error for one field of this file, to be raised by the caller.

        Parameters
        ----------
        fld : str
            Dotted field name, e.g. ``agents[3].sensor.scale``.
        msg : str
            What is wrong and how to fix it.

        Returns
        -------
        ScenarioError
            Not raised here: ``raise rd.fail(...)`` keeps the raise visible at the call.
        """
        return ScenarioError(self.path, fld, msg)

    def table(self, obj: Any, fld: str, allowed: tuple[str, ...]) -> dict[str, Any]:
        """Check that a value is a table whose keys are all allowed.

        Parameters
        ----------
        obj : Any
            The parsed TOML value.
        fld : str
            Its dotted field name (``""`` for the top level).
        allowed : tuple of str
            The keys it may have; none is required here.

        Returns
        -------
        dict
            ``obj`` itself.

        Raises
        ------
        ScenarioError
            If ``obj`` is not a table, or at the first unknown key (field ``fld.key``,
            message from :func:`suggest`).
        """
        if not isinstance(obj, dict):
            raise self.fail(fld, f"must be a table, got {type(obj).__name__}")
        for key in obj:
            if key not in allowed:
                raise self.fail(f"{fld}.{key}" if fld else key, suggest(key, allowed))
        return obj

    def number(self, obj: Any, fld: str, *, positive: bool = False, nonneg: bool = False) -> float:
        """Read a finite number (an integer or a float; a boolean is not a number).

        Parameters
        ----------
        obj : Any
            The parsed TOML value.
        fld : str
            Its dotted field name.
        positive : bool, optional
            Require ``> 0``.
        nonneg : bool, optional
            Require ``>= 0``.

        Returns
        -------
        float

        Raises
        ------
        ScenarioError
            If ``obj`` is not a number, is not finite, or breaks a bound asked for.
        """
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

    def read(self, key: Key, obj: Any, fld: str, length: int = 0) -> Any:
        """Read a value as its :class:`~driftswarm.schema.fields.Key` says: its type, then
        its bounds and choices.

        Parameters
        ----------
        key : Key
            The key's entry in :mod:`driftswarm.schema.fields`; only ``number``,
            ``integer``, ``choice`` and ``vector`` keys are read here (the others are
            tables, or need the scenario's dimension rules).
        obj : Any
            The parsed TOML value.
        fld : str
            Its dotted field name.
        length : int, optional
            A vector's required length.

        Returns
        -------
        float, int, str or ndarray of float64
            The value.

        Raises
        ------
        ScenarioError
            ``must be > L`` / ``must be >= L`` below the lower bound, ``must be at most
            H`` above the upper one (for a vector: a component's magnitude, naming
            ``fld[i]``), ``must be one of ...`` for a choice.
        """
        if key.type == "choice":
            if not isinstance(obj, str) or obj not in key.choices:
                raise self.fail(fld, f"must be one of {', '.join(key.choices)}, got {obj!r}")
            return obj
        if key.type == "vector":
            vec = self.vector(obj, fld, length)
            if key.high is not None:
                for i, x in enumerate(vec):
                    if not abs(x) <= key.high:
                        raise self.fail(f"{fld}[{i}]", f"must be within ±{key.high:g}, got {x:g}")
            return vec
        if key.type == "integer":
            val: float = self.integer(obj, fld)
        elif key.type == "number":
            val = self.number(obj, fld)
        else:
            raise TypeError(f"{fld}: a {key.type} key is not read by Reader.read")
        if key.low is not None and (val <= key.low if key.low_open else val < key.low):
            raise self.fail(fld, f"must be {'>' if key.low_open else '>='} {key.low:g}, "
                                 f"got {obj!r}")
        self.at_most(val, fld, key.high)
        return val

    def at_most(self, val: float, fld: str, high: float | None) -> float:
        """``val`` if it is at most ``high`` (no bound when ``high`` is None).

        Raises
        ------
        ScenarioError
            ``must be at most H, got V``.
        """
        if high is not None and not val <= high:
            raise self.fail(fld, f"must be at most {high:g}, got {val:g}")
        return val

    def integer(self, obj: Any, fld: str, *, minimum: int | None = None) -> int:
        """Read an integer (a boolean or a float such as ``1.0`` is not one).

        Parameters
        ----------
        obj : Any
            The parsed TOML value.
        fld : str
            Its dotted field name.
        minimum : int or None, optional
            Require ``>= minimum``.

        Returns
        -------
        int

        Raises
        ------
        ScenarioError
            If ``obj`` is not an integer or is below ``minimum``.
        """
        if isinstance(obj, bool) or not isinstance(obj, int):
            raise self.fail(fld, f"must be an integer, got {obj!r}")
        if minimum is not None and obj < minimum:
            raise self.fail(fld, f"must be >= {minimum}, got {obj!r}")
        return int(obj)

    def vector(self, obj: Any, fld: str, length: int) -> FloatArray:
        """Read a list of ``length`` finite numbers.

        A plain list of ints and floats of the right length takes a fast path (one
        array conversion and one finiteness check, the case of every well-formed file);
        anything else is checked element by element for the precise message.

        Parameters
        ----------
        obj : Any
            The parsed TOML value.
        fld : str
            Its dotted field name; an element's error names ``fld[i]``.
        length : int
            The required number of elements (the scenario's ``dim``, or 3).

        Returns
        -------
        ndarray of float64, shape (length,)

        Raises
        ------
        ScenarioError
            If ``obj`` is not a list, has the wrong length, or an element is not a finite
            number (see :meth:`number`).
        """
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
