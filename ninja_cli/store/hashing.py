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


def _hasher(dtype: np.dtype, shape: tuple[int, ...]) -> Any:
    h = hashlib.sha256()
    h.update(f"{dtype.str}|{tuple(shape)}|".encode())
    return h


def values_digest(values: np.ndarray, dtype: np.dtype, shape: tuple[int, ...]) -> str:
    """`array_digest` of values already read into memory (`dtype` and `shape` as stored), so a
    loader checks what it read without decoding the chunks a second time."""
    dtype = np.dtype(dtype).newbyteorder("<")
    h = _hasher(dtype, shape)
    if values.size:
        h.update(np.ascontiguousarray(values, dtype=dtype).tobytes())
    return h.hexdigest()


def array_digest(array: zarr.Array, path: str) -> str:
    """sha256 of the array's little-endian C-order bytes, with dtype and shape mixed in."""
    dtype = np.dtype(array.dtype).newbyteorder("<")
    h = _hasher(dtype, tuple(array.shape))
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


def problems(group: zarr.Group, content_hash: str) -> list[str]:
    """What differs between a version's arrays and its committed manifest and hash (empty: intact).

    Every array is decoded and hashed, so a flipped byte, a truncated chunk and an edited
    manifest are all found."""
    expected: dict[str, dict[str, Any]] = dict(group.attrs)["manifest"]
    found = dict(iter_arrays(group))
    found_problems = [f"array '{p}' is missing" for p in sorted(set(expected) - set(found))]
    found_problems += [f"array '{p}' is not in the manifest" for p in sorted(set(found) - set(expected))]
    for path in sorted(set(expected) & set(found)):
        array: zarr.Array = found[path]
        want = expected[path]
        if list(array.shape) != want["shape"]:
            found_problems.append(f"array '{path}' has shape {list(array.shape)}, committed {want['shape']}")
            continue
        try:
            digest = array_digest(array, path)
        except CorruptDataError as e:
            found_problems.append(str(e))
            continue
        if digest != want["sha256"]:
            found_problems.append(f"array '{path}' content differs from the committed hash")
    if not found_problems and manifest_hash(expected) != content_hash:
        found_problems.append("the manifest does not match the content hash (attributes edited)")
    return found_problems
