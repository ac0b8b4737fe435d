"""Stage augment-tolerance: demos (+ their cores) → a `policy-data` version of training tuples.

Only the tuples are stored (core index, τ, current pose, label action, next pose); the policy's
images are rendered from them at training time, so the dataset stays a few MB at any preset.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass

import numpy as np

from ninja_cli.datasets.coreset import CoreSet
from ninja_cli.datasets.demos import DemoSet
from ninja_cli.errors import NinjaError
from ninja_cli.learning.augment import AugmentConfig, Tuples, augment_demo
from ninja_cli.store import Dataset, Store, writer
from ninja_cli.store.refs import Ref
from ninja_cli.store.store import find_matching

STAGE = "augment-tolerance"


@dataclass(frozen=True)
class AugmentSummary:
    ref: str
    kind: str  # adaptive | non_adaptive
    tuples: int
    demos: int
    reused: bool  # an identical version existed; nothing was computed
    seconds: float


def resolve_inputs(store: Store, demos_ref: str, cores_ref: str | None) -> tuple[Dataset, CoreSet]:
    """The demos and the cores they were optimized on; refuse cores that are not theirs."""
    demos = store.open(demos_ref, expect_kind="demos", verify=True)
    parent = next((p for p in demos.attrs["parents"] if p["kind"] == "cores"), None)
    if parent is None:
        raise NinjaError(
            f"{demos.ref} records no cores parent; regenerate it with `roboninja optimize-demos`"
        )
    if cores_ref is None:
        cores = store.open(Ref("cores", version=parent["version"]), verify=True)
    else:
        cores = store.open(cores_ref, expect_kind="cores", verify=True)
    if cores.content_hash != parent["hash"]:
        raise NinjaError(
            f"{demos.ref} was optimized on cores@v{parent['version']} ({parent['hash'][:12]}), "
            f"not on {cores.ref} ({cores.content_hash[:12]}); pass --cores cores@v{parent['version']}"
        )
    return demos, CoreSet(cores)


def params_of(config: AugmentConfig) -> dict:
    return {"augmentation": asdict(config.effective)}


def run(store: Store, demos_ref: str, cores_ref: str | None, config: AugmentConfig) -> AugmentSummary:
    t0 = time.perf_counter()
    demos_ds, cores = resolve_inputs(store, demos_ref, cores_ref)
    demos = DemoSet(demos_ds)
    kind = "adaptive" if config.adaptive else "non_adaptive"
    params = params_of(config)
    parents = [demos_ds, cores.dataset]
    existing = find_matching(store, "policy-data", STAGE, params, parents)
    if existing is not None:
        return AugmentSummary(existing.ref, kind, existing.group["data/step"].shape[0], len(demos), True, 0.0)
    g = demos_ds.group
    tail_actions, tail_starts = g["history/tail_actions"], g["history/tail_starts"]
    scene = cores.scene
    parts = [
        augment_demo(i, tail_starts[i], tail_actions[i], config, scene.step_length) for i in range(len(demos))
    ]
    tuples = Tuples.concatenate(parts)
    core_index = demos.core_index[tuples.demo]
    rows = config.samples_per_step * int(g["history/tail_actions"].shape[2])
    with writer(store, "policy-data", stage=STAGE, params=params, parents=parents) as w:
        w.array("data/core_index", core_index.astype(np.int64), chunk_rows=rows * 16)
        w.array("data/demo", tuples.demo.astype(np.int64), chunk_rows=rows * 16)
        w.array("data/step", tuples.step.astype(np.int64), chunk_rows=rows * 16)
        w.array("data/iteration", tuples.iteration.astype(np.int64), chunk_rows=rows * 16)
        w.array("data/tolerance", tuples.tolerance, chunk_rows=rows * 16)
        w.array("data/pose", tuples.pose, chunk_rows=rows * 16)
        w.array("data/action", tuples.action, chunk_rows=rows * 16)
        w.array("data/next_pose", tuples.next_pose, chunk_rows=rows * 16)
        w.attrs.update(
            kind=kind,
            augmentation=asdict(config.effective),
            scene=asdict(scene),
            image=asdict(cores.image),
        )
    assert w.dataset is not None
    return AugmentSummary(w.dataset.ref, kind, len(tuples.step), len(demos), False, time.perf_counter() - t0)
