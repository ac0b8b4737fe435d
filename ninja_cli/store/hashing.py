"""Content hashes: a sha256 per array and one over the sorted manifest of them.

The manifest is stored with the dataset, so `verify` can say exactly which array changed.
Arrays are hashed block by block along axis 0, so memory stays bounded by a chunk row.
"""

from __future__ import annotations

import hashlib
import json
from typing import Any

import numpy as np
import zarr

from ninja_cli.errors import CorruptDataError


def iter_arrays(group: zarr.Group) -> list[tuple[str, zarr.Array]]:
    """All arrays below `group`, as (path, array), sorted by path."""
    found = [(path, node) for path, node in group.members(max_depth=None) if isinstance(node, zarr.Array)]
    return sorted(found, key=lambda item: item[0])


def array_digest(array: zarr.Array, path: str) -> str:
    """sha256 of the array's little-endian C-order bytes, with dtype and shape mixed in."""
    h = hashlib.sha256()
    dtype = np.dtype(array.dtype).newbyteorder("<")
    h.update(f"{dtype.str}|{tuple(array.shape)}|".encode())
    if array.size:
        rows = max(1, array.chunks[0]) if array.ndim else 1
        n = array.shape[0] if array.ndim else 1
        for start in range(0, n, rows):
            try:
                block = array[start : start + rows] if array.ndim else array[()]
            except Exception as e:  # zarr/numcodecs raise many types for undecodable chunks
                raise CorruptDataError(
                    f"array '{path}': chunk at row {start} cannot be decoded ({type(e).__name__}: {e})"
                ) from e
            h.update(np.ascontiguousarray(block, dtype=dtype).tobytes())
    return h.hexdigest()


def build_manifest(group: zarr.Group) -> dict[str, dict[str, Any]]:
    """Per-array dtype, shape and digest, keyed by path."""
    return {
        path: {
            "dtype": np.dtype(array.dtype).str,
            "shape": list(array.shape),
            "sha256": array_digest(array, path),
        }
        for path, array in iter_arrays(group)
    }


def manifest_hash(manifest: dict[str, dict[str, Any]]) -> str:
    """One hash over the sorted manifest: equal array contents give equal hashes."""
    canonical = json.dumps(manifest, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(canonical.encode()).hexdigest()
