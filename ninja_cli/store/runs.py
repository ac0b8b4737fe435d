"""Resumable work areas for long stages: finished parts persist at once, the version commits last.

A run is identified by its stage and a hash of everything that determines its output
(parameters and input content hashes), so rerunning the same command finds the parts already
done, while a changed parameter starts a separate run instead of mixing results. Parts are
written to a temporary file and renamed, so a SIGKILL never leaves a half-written part.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from ninja_cli.store.attrs import json_safe
from ninja_cli.store.store import Store

RUNS_DIR = ".runs"


class RunDir:
    def __init__(self, store: Store, stage: str, identity: dict[str, Any]) -> None:
        canonical = json.dumps(json_safe(identity), sort_keys=True, separators=(",", ":"))
        self.run_id = hashlib.sha256(canonical.encode()).hexdigest()[:16]
        self.path = store.root / RUNS_DIR / f"{stage}-{self.run_id}"
        self.path.mkdir(parents=True, exist_ok=True)
        identity_file = self.path / "identity.json"
        if not identity_file.exists():
            _atomic_write(identity_file, canonical.encode())

    def part_path(self, key: str) -> Path:
        return self.path / f"{key}.npz"

    def save_part(self, key: str, arrays: dict[str, np.ndarray], meta: dict[str, Any]) -> None:
        """Persist one finished unit of work (arrays plus JSON metadata), atomically."""
        tmp = self.path / f".{key}.{os.getpid()}.tmp.npz"
        np.savez(tmp, __meta__=np.frombuffer(json.dumps(json_safe(meta)).encode(), dtype=np.uint8), **arrays)
        with tmp.open("rb") as f:
            os.fsync(f.fileno())
        os.replace(tmp, self.part_path(key))

    def load_part(self, key: str) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        with np.load(self.part_path(key), allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files if k != "__meta__"}
            meta = json.loads(bytes(data["__meta__"]).decode())
        return arrays, meta

    def done(self) -> set[str]:
        return {p.stem for p in self.path.glob("*.npz") if not p.name.startswith(".")}

    def remove(self) -> None:
        self.remove_path(self.path)

    @staticmethod
    def remove_path(path: Path) -> None:
        shutil.rmtree(path, ignore_errors=True)


def _atomic_write(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)
