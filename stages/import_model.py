"""Stage import-model: an exported model folder (`roboninja data export`) → a model version again.

The export's config.json carries its lineage (`source`: ref, content hash and the tree of its
parents' refs and hashes), and the new version keeps it as `attrs["exported_from"]`, so `data
show` says where it came from and `--plot` can find its cores by content hash. Parents that this
store holds with the same content hash become real parents; the others stay only in that record.
Exports of older roboninja versions (`type`, no lineage) import with what they carry.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from ninja_cli.datasets.models import (
    EXPORTED_ATTRS,
    export_architecture,
    export_kind,
    read_export,
    read_prior,
    write_weights,
)
from ninja_cli.errors import NinjaError
from ninja_cli.store import Dataset, Store, writer
from ninja_cli.store.refs import Ref


def parents_here(store: Store, source: dict[str, Any]) -> list[Dataset]:
    """The export's direct parents that `store` holds with the same content hash."""
    found = []
    for parent in source.get("parents", []):
        try:
            found.append(store.open(Ref(parent["ref"].partition("@")[0], hash_prefix=parent["hash"])))
        except (NinjaError, KeyError):
            continue
    return found


def run(store: Store, folder: Path) -> Dataset:
    config, net = read_export(folder)
    kind = export_kind(config)
    source = config.get("source", {})
    params = {
        "source": {k: source[k] for k in ("ref", "content_hash") if k in source},
        "folder": str(folder.resolve()),
    }
    history = config.get("history", {})
    prior = read_prior(folder) if kind == "estimator" else None
    parents = parents_here(store, source)
    with writer(store, kind, stage="import-model", params=params, parents=parents) as w:
        write_weights(w, net, export_architecture(config))
        w.array("history/train_loss", np.asarray(history.get("train_loss", []), np.float64))
        if prior is not None:
            w.array("prior/p_core", prior)
        else:
            w.array("history/val_loss", np.asarray(history.get("val_loss", []), np.float64))
        w.attrs.update({k: config[k] for k in EXPORTED_ATTRS if k in config})
        if source:
            w.attrs["exported_from"] = {
                "roboninja_version": config.get("roboninja_version"),
                **source,
                "parents": source.get("parents", []),
            }
    assert w.dataset is not None
    return w.dataset
