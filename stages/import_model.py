"""Stage import-model: an exported `model.safetensors` + `config.json` → a model version again.

The source's lineage cannot travel with two files, so the new version records where it came
from (the exported ref and content hash) in its parameters instead of as parents.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ninja_cli.datasets.models import read_export, write_weights
from ninja_cli.store import Dataset, Store, writer


def run(store: Store, folder: Path) -> Dataset:
    config, net = read_export(folder)
    kind = config["type"]
    params = {"source": config.get("source", {}), "folder": str(folder.resolve())}
    with writer(store, kind, stage="import-model", params=params) as w:
        write_weights(w, net)
        w.array("history/train_loss", np.zeros(0))
        if kind == "estimator":
            w.array("prior/p_core", np.zeros((0, 0), np.float32))
        else:
            w.array("history/val_loss", np.zeros(0))
        w.attrs.update(
            {
                k: v
                for k, v in config.items()
                if k not in ("type", "architecture", "roboninja_version", "source")
            }
        )
    assert w.dataset is not None
    return w.dataset
