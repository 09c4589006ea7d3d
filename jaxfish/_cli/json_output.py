"""The one JSON writer of the command line: strict JSON, non-finite numbers as null."""

from __future__ import annotations

import json
import math
import pathlib
import sys
from typing import Any

import numpy as np


def clean(value: Any) -> Any:
    """`value` as plain JSON data.

    Dicts (keys as strings), lists and tuples are cleaned recursively; numpy and JAX arrays
    and scalars become Python numbers or nested lists; NaN and infinities become `None`
    (JSON `null`); complex numbers become `{"real": ..., "imag": ...}`; paths become
    strings. Any other object is written as its `str`.
    """
    if value is None or isinstance(value, (bool, str, int)):
        return value
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, complex):
        return {"real": clean(value.real), "imag": clean(value.imag)}
    if isinstance(value, dict):
        return {str(k): clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [clean(v) for v in value]
    if isinstance(value, pathlib.PurePath):
        return str(value)
    if hasattr(value, "__array__"):
        return clean(np.asarray(value).tolist())
    if isinstance(value, np.generic):
        return clean(value.item())
    return str(value)


def dumps(value: Any, *, indent: int | None = 2) -> str:
    """`value` as strict JSON text (`json.dumps(clean(value), allow_nan=False)`)."""
    return json.dumps(clean(value), indent=indent, allow_nan=False)


def write(value: Any, stream=None, *, indent: int | None = 2) -> None:
    """Write `dumps(value)` and a newline to `stream` (default `sys.stdout`)."""
    stream = sys.stdout if stream is None else stream
    stream.write(dumps(value, indent=indent) + "\n")
