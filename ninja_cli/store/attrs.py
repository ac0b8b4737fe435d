"""Make values safe for zarr attributes, which must be strict JSON.

zarr 3 rejects numpy scalars, and after one failed set a group's attrs stay broken until it is
reopened; NaN would be written as a bare token that strict parsers refuse. So everything is
converted (or refused) before it reaches zarr.
"""

from __future__ import annotations

import math
from enum import Enum
from pathlib import Path
from typing import Any

import numpy as np


def json_safe(value: Any) -> Any:
    """Return `value` as plain JSON data; raise ValueError on NaN/inf or unknown types."""
    if isinstance(value, Enum):
        return json_safe(value.value)
    if isinstance(value, bool | None | str):
        return value
    if isinstance(value, int | np.integer):
        return int(value)
    if isinstance(value, float | np.floating):
        f = float(value)
        if not math.isfinite(f):
            raise ValueError(f"attribute value {f!r} is not finite; store it in an array instead")
        return f
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, np.ndarray):
        return json_safe(value.tolist())
    if isinstance(value, dict):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    raise ValueError(f"cannot store {type(value).__name__} in dataset attributes")


def flatten(tree: dict[str, Any], sep: str = ".", prefix: str = "") -> dict[str, Any]:
    """Nested dicts as one level, keys joined by `sep` (config checks, TensorBoard's hparams)."""
    out: dict[str, Any] = {}
    for key, value in tree.items():
        if isinstance(value, dict):
            out |= flatten(value, sep, f"{prefix}{key}{sep}")
        else:
            out[f"{prefix}{key}"] = value
    return out
