"""Atomic, numbered commits of dataset versions.

A version is written into a private staging folder, hashed, fsynced, made read-only, and only
then renamed to `<kind>/v<N>` while holding the store lock. A writer killed at any point
leaves at most a staging folder, which is invisible to readers and removed by the next writer;
two concurrent writers get distinct version numbers because numbering and rename happen under
one `flock`, which the kernel releases when a process dies.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import fcntl
import os
import shutil
import socket
import stat
import uuid
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numcodecs
import numpy as np
import zarr

from ninja_cli import __version__
from ninja_cli.errors import StoreError
from ninja_cli.store.attrs import json_safe
from ninja_cli.store.hashing import build_manifest, manifest_hash
from ninja_cli.store.schemas import schema_for, validate_group
from ninja_cli.store.store import STAGED, Dataset, Store, open_version_group

STAGING_DIR = ".staging"
LOCK_FILE = ".lock"
CHUNK_BYTES = 2 * 1024 * 1024  # ~2 MB chunks along axis 0, as diffusion_policy's ReplayBuffer
_COMPRESSOR = numcodecs.Blosc(cname="zstd", clevel=3, shuffle=numcodecs.Blosc.SHUFFLE)


class DatasetWriter:
    """Collects the arrays and attributes of one new version in its staging folder."""

    def __init__(self, staging: Path, kind: str) -> None:
        self.staging = staging
        self.kind = kind
        self.group = zarr.open_group(str(staging), mode="w", zarr_format=2)
        self.attrs: dict[str, Any] = {}
        self.dataset: Dataset | None = None  # set once committed

    def array(
        self, path: str, data: np.ndarray, *, chunk_rows: int | None = None, compress: bool = True
    ) -> None:
        """Write one array, chunked along axis 0 only (whole rows, ~2 MB per chunk)."""
        data = np.asarray(data)
        if chunk_rows is None:
            row_bytes = max(1, data.itemsize * int(np.prod(data.shape[1:], dtype=np.int64)))
            chunk_rows = max(1, CHUNK_BYTES // row_bytes)
        n = data.shape[0] if data.ndim else 1
        chunks = (max(1, min(chunk_rows, n)), *data.shape[1:]) if data.ndim else ()
        arr = self.group.create_array(
            path,
            shape=data.shape,
            dtype=data.dtype,
            chunks=chunks,
            compressors=_COMPRESSOR if compress else None,
        )
        if data.size:
            arr[...] = data


def _lock(root: Path) -> int:
    fd = os.open(root / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o644)
    fcntl.flock(fd, fcntl.LOCK_EX)
    return fd


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_stale_staging(root: Path) -> list[Path]:
    """Delete staging folders left by dead writers on this host; return what was removed."""
    staging_root = root / STAGING_DIR
    removed = []
    if not staging_root.is_dir():
        return removed
    host = socket.gethostname()
    for folder in staging_root.iterdir():
        parts = folder.name.split(".")
        if len(parts) < 4 or parts[-3] != host or not parts[-2].isdigit():
            continue
        if not _pid_alive(int(parts[-2])):
            shutil.rmtree(folder, ignore_errors=True)
            removed.append(folder)
    return removed


def _fsync_tree_and_freeze(folder: Path) -> None:
    """fsync every file and make it read-only, so a published version cannot be edited by mistake."""
    for path in sorted(folder.rglob("*")):
        if path.is_file():
            with path.open("rb") as f:
                os.fsync(f.fileno())
            path.chmod(stat.S_IRUSR | stat.S_IRGRP | stat.S_IROTH)
    _fsync_dir(folder)


def _fsync_dir(folder: Path) -> None:
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _publish(staging: Path, kind_dir: Path, store: Store, kind: str) -> int:
    """Rename `staging` to the next free `v<N>` under the store lock; return N."""
    fd = _lock(store.root)
    try:
        kind_dir.mkdir(parents=True, exist_ok=True)
        version = (store.versions(kind) or [0])[-1] + 1
        os.rename(staging, kind_dir / f"v{version}")
        _fsync_dir(kind_dir)
        return version
    finally:
        fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)


@contextlib.contextmanager
def writer(
    store: Store,
    kind: str,
    *,
    stage: str,
    params: dict[str, Any],
    parents: Sequence[Dataset] = (),
    before_publish: Callable[[Dataset], None] | None = None,
) -> Iterator[DatasetWriter]:
    """Stage a new version of `kind`; on clean exit validate, hash and publish it atomically.

    On an exception the staging folder is removed and nothing becomes visible. `before_publish`
    gets the version as it will be published (hashed, frozen, readable; `STAGED` as its number)
    and may wait or raise: `roboninja train` holds the adaptive policy there until the other
    policies are committed, and evaluates it meanwhile.
    """
    schema = schema_for(kind)
    try:
        store.root.mkdir(parents=True, exist_ok=True)
        (store.root / STAGING_DIR).mkdir(exist_ok=True)
    except OSError as e:
        raise StoreError(f"cannot create data directory {store.root}: {e.strerror}") from e
    remove_stale_staging(store.root)
    name = f"{kind}.{socket.gethostname()}.{os.getpid()}.{uuid.uuid4().hex[:8]}"
    staging = store.root / STAGING_DIR / name
    w = DatasetWriter(staging, kind)
    try:
        yield w
        w.group.attrs.update(json_safe(w.attrs))
        validate_group(w.group, kind, f"new {kind} dataset", committed=False)
        manifest = build_manifest(w.group)
        w.group.attrs.update(
            json_safe(
                {
                    "schema": {"name": schema.name, "version": schema.version},
                    "stage": stage,
                    "params": params,
                    "parents": [p.as_parent() for p in parents],
                    "package_version": __version__,
                    "created": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
                    "content_hash": manifest_hash(manifest),
                    "manifest": manifest,
                }
            )
        )
        zarr.consolidate_metadata(str(staging), zarr_format=2)
        _fsync_tree_and_freeze(staging)
        if before_publish is not None:
            staged = open_version_group(staging, kind, f"{kind} (staged)")
            before_publish(Dataset(kind, STAGED, staging, staged))
        version = _publish(staging, store.root / kind, store, kind)
    finally:
        if staging.exists():
            shutil.rmtree(staging, ignore_errors=True)
    path = store.version_path(kind, version)
    w.dataset = Dataset(kind, version, path, open_version_group(path, kind, f"{kind}@v{version}"))
