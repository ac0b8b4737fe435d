"""Read-only views of a store for `roboninja data`: listings, descriptions, verify, lineage."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from ninja_cli.errors import NinjaError
from ninja_cli.store.hashing import iter_arrays, problems
from ninja_cli.store.refs import Ref
from ninja_cli.store.store import Dataset, Store


def folder_bytes(dataset: Dataset) -> int:
    return sum(p.stat().st_size for p in dataset.path.rglob("*") if p.is_file())


@dataclass(frozen=True)
class VersionSummary:
    ref: str
    kind: str
    version: int
    size_bytes: int
    created: str
    stage: str
    content_hash: str
    parents: list[str]
    error: str | None = None  # set when the version cannot be opened


def list_versions(store: Store) -> list[VersionSummary]:
    """Every version of every kind; unreadable ones are listed with their error, not skipped."""
    rows = []
    for kind in store.kinds():
        for version in store.versions(kind):
            ref = f"{kind}@v{version}"
            try:
                ds = store.open(Ref(kind, version=version))
            except NinjaError as e:
                rows.append(VersionSummary(ref, kind, version, 0, "", "", "", [], error=str(e)))
                continue
            attrs = ds.attrs
            rows.append(
                VersionSummary(
                    ref,
                    kind,
                    version,
                    folder_bytes(ds),
                    attrs["created"],
                    attrs["stage"],
                    ds.content_hash,
                    [f"{p['kind']}@v{p['version']}" for p in attrs["parents"]],
                )
            )
    return rows


def describe(dataset: Dataset) -> dict[str, Any]:
    """Attributes (minus the bulky manifest) and the shape, dtype and chunks of every array."""
    attrs = dataset.attrs
    attrs.pop("manifest", None)
    arrays = {
        path: {"shape": list(a.shape), "dtype": str(a.dtype), "chunks": list(a.chunks)}
        for path, a in iter_arrays(dataset.group)
    }
    return {
        "ref": dataset.ref,
        "path": str(dataset.path),
        "attrs": attrs,
        "arrays": arrays,
        "size_bytes": folder_bytes(dataset),
    }


@dataclass
class VerifyResult:
    ref: str
    ok: bool
    problems: list[str] = field(default_factory=list)


def verify_version(store: Store, kind: str, version: int) -> VerifyResult:
    """Recompute every array's hash and compare with the committed manifest."""
    ref = f"{kind}@v{version}"
    try:
        ds = store.open(Ref(kind, version=version))
    except NinjaError as e:
        return VerifyResult(ref, False, [str(e)])
    found = problems(ds.group, ds.content_hash)
    return VerifyResult(ref, not found, found)


def lineage(store: Store, dataset: Dataset, _seen: frozenset[str] = frozenset()) -> dict[str, Any]:
    """The tree of parents, each checked against the hash the child recorded."""
    node: dict[str, Any] = {
        "ref": dataset.ref,
        "hash": dataset.content_hash,
        "stage": dataset.attrs["stage"],
        "parents": [],
    }
    for parent in dataset.attrs["parents"]:
        pref = f"{parent['kind']}@v{parent['version']}"
        entry: dict[str, Any] = {"ref": pref, "hash": parent["hash"], "parents": []}
        if pref in _seen:
            entry["error"] = "cycle"
        else:
            try:
                pds = store.open(Ref(parent["kind"], version=parent["version"]))
            except NinjaError as e:
                entry["error"] = f"missing: {e}"
            else:
                entry = lineage(store, pds, _seen | {dataset.ref})
                if pds.content_hash != parent["hash"]:
                    entry["error"] = "content changed since the child was made"
        node["parents"].append(entry)
    return node
