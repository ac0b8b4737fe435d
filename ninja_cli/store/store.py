"""The versioned dataset store: `<root>/<kind>/v<N>/`, each version an immutable zarr group.

Versions are published by `ninja_cli.store.commit`; this module finds, resolves and opens
them, validating the schema on every read.
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zarr

from ninja_cli.errors import CorruptDataError, RefError, SchemaError, StoreError
from ninja_cli.store.hashing import problems
from ninja_cli.store.refs import KIND_RE, Ref, parse_ref
from ninja_cli.store.schemas import schema_for, validate_group

_VERSION_DIR = re.compile(r"^v([1-9][0-9]*)$")
STAGED = 0  # the version of a Dataset read in its staging folder, before it has a number


@dataclass(frozen=True)
class Dataset:
    """One committed, schema-checked dataset version, open read-only (or, with version
    `STAGED`, one hashed and frozen but not yet published: `commit.writer`'s `before_publish`)."""

    kind: str
    version: int
    path: Path
    group: zarr.Group

    @property
    def ref(self) -> str:
        return f"{self.kind} (staged)" if self.version == STAGED else f"{self.kind}@v{self.version}"

    @property
    def attrs(self) -> dict[str, Any]:
        return dict(self.group.attrs)

    @property
    def content_hash(self) -> str:
        return str(self.group.attrs["content_hash"])

    def as_parent(self) -> dict[str, Any]:
        """How a child dataset records this one in its `parents` attribute."""
        if self.version == STAGED:
            raise StoreError(f"{self.ref} is not published yet: nothing can record it as a parent")
        return {"kind": self.kind, "version": self.version, "hash": self.content_hash}


class Store:
    """A store root. Reading never modifies it; writing goes through `commit.writer`."""

    def __init__(self, root: Path | str) -> None:
        self.root = Path(root)

    def require_exists(self) -> None:
        if self.root.exists() and not self.root.is_dir():
            raise StoreError(
                f"data directory {self.root} is a file, not a folder (set --data-dir or ROBONINJA_DATA)"
            )
        if not self.root.is_dir():
            raise StoreError(f"data directory {self.root} does not exist (set --data-dir or ROBONINJA_DATA)")

    def kinds(self) -> list[str]:
        """Kinds with at least one committed version."""
        self.require_exists()
        return sorted(
            p.name
            for p in self.root.iterdir()
            if p.is_dir() and KIND_RE.match(p.name) and self.versions(p.name)
        )

    def versions(self, kind: str) -> list[int]:
        """Committed version numbers of `kind`, ascending."""
        folder = self.root / kind
        if not folder.is_dir():
            return []
        found = (_VERSION_DIR.match(p.name) for p in folder.iterdir() if p.is_dir())
        return sorted(int(m.group(1)) for m in found if m)

    def version_path(self, kind: str, version: int) -> Path:
        return self.root / kind / f"v{version}"

    def resolve(self, ref: Ref | str) -> tuple[str, int]:
        """The (kind, version) a reference names, or a RefError that says what exists."""
        self.require_exists()
        ref = parse_ref(ref) if isinstance(ref, str) else ref
        versions = self.versions(ref.kind)
        if not versions:
            known = ", ".join(self.kinds()) or "none"
            raise RefError(f"{ref}: no '{ref.kind}' datasets in {self.root} (kinds present: {known})")
        if ref.latest:
            return ref.kind, versions[-1]
        if ref.version is not None:
            if ref.version not in versions:
                raise RefError(
                    f"{ref}: no such version in {self.root} (have v{versions[0]}..v{versions[-1]})"
                )
            return ref.kind, ref.version
        matches = [
            (v, h) for v in versions if (h := self._hash_of(ref.kind, v)).startswith(ref.hash_prefix or "")
        ]
        if not matches:
            raise RefError(
                f"{ref}: no '{ref.kind}' version has a content hash starting with {ref.hash_prefix}"
            )
        if len({h for _, h in matches}) > 1:
            listed = ", ".join(f"v{v} ({h[:12]})" for v, h in matches)
            raise RefError(f"{ref}: hash prefix is ambiguous, matches {listed}; give more digits")
        return ref.kind, matches[0][0]  # identical contents: the oldest version is canonical

    def _hash_of(self, kind: str, version: int) -> str:
        attrs_file = self.version_path(kind, version) / ".zattrs"
        try:
            return str(json.loads(attrs_file.read_text()).get("content_hash", ""))
        except (OSError, ValueError):
            return ""

    def open(self, ref: Ref | str, *, expect_kind: str | None = None, verify: bool = False) -> Dataset:
        """Open a committed version read-only, validating its schema.

        `verify` also decodes and hashes every array against the committed manifest, as `data
        verify` does (20-70 ms a quick-preset version, docs/benchmarks.md): stages verify what
        they read, so a flipped byte or a truncated chunk is one line, not a silent wrong result
        or a traceback."""
        kind, version = self.resolve(ref)
        if expect_kind is not None and kind != expect_kind:
            raise RefError(f"{ref}: is a '{kind}' dataset, this needs '{expect_kind}'")
        path = self.version_path(kind, version)
        ds = Dataset(kind, version, path, open_version_group(path, kind, f"{kind}@v{version}"))
        return self.verify(ds) if verify else ds

    @staticmethod
    def verify(ds: Dataset) -> Dataset:
        """`ds` itself if every array matches its committed hash, else one CorruptDataError line."""
        found = problems(ds.group, ds.content_hash)
        if found:
            more = f" (+{len(found) - 1} more)" if len(found) > 1 else ""
            raise CorruptDataError(
                f"{ds.ref} is corrupt: {found[0]}{more}; see `roboninja data verify {ds.ref}`"
            )
        return ds

    def newest(
        self,
        of: str,
        match: Callable[[Dataset], bool] | None = None,
        *,
        skip_unreadable: bool = False,
        **attrs: Any,
    ) -> Dataset | None:
        """The newest committed version of kind `of` whose attributes hold `attrs` and that `match`
        accepts, or None. An unreadable version raises, unless `skip_unreadable`."""
        if not self.root.is_dir():
            return None
        for version in reversed(self.versions(of)):
            try:
                ds = self.open(Ref(of, version=version))
            except (SchemaError, RefError):
                if skip_unreadable:
                    continue
                raise
            found = ds.attrs
            if all(found.get(k) == v for k, v in attrs.items()) and (match is None or match(ds)):
                return ds
        return None


def open_version_group(path: Path, kind: str, where: str) -> zarr.Group:
    """Open a version folder as consolidated zarr v2 and validate it against `kind`'s schema."""
    if not (path / ".zmetadata").is_file():
        if (path / "zarr.json").is_file():
            raise SchemaError(
                f"{where} ({path}): foreign zarr (format 3); roboninja datasets are zarr format 2"
            )
        raise SchemaError(f"{where} ({path}): not a committed roboninja dataset (no consolidated metadata)")
    try:
        group = zarr.open_consolidated(str(path), mode="r", zarr_format=2)
    except Exception as e:  # zarr raises assorted types for unreadable metadata
        raise SchemaError(f"{where} ({path}): unreadable zarr metadata ({type(e).__name__}: {e})") from e
    validate_group(group, kind, where)
    return group


def find_matching(
    store: Store, kind: str, stage: str, params: dict[str, Any], parents: list[Dataset]
) -> Dataset | None:
    """The newest committed version of `kind` that `stage` made from these parents with these
    parameters (compared as stored JSON), or None: how a pipeline skips work already done. Only a
    version of the current schema counts: an older one still reads, but lacks what a run writes now
    (an `evaluation`/1 has no data/action)."""
    from ninja_cli.store.attrs import json_safe

    want_params = json.loads(json.dumps(json_safe(params)))
    want_parents = [p.as_parent() for p in parents]
    current = schema_for(kind).version
    return store.newest(
        kind,
        lambda ds: ds.attrs["schema"]["version"] == current,
        skip_unreadable=True,
        stage=stage,
        params=want_params,
        parents=want_parents,
    )
