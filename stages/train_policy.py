"""Stage train-policy: policy-data (+ its cores) → a `policy` version, then its own validation.

The kind (adaptive or non-adaptive) follows from the data. Whole demos are held out for the
validation loss curve; after training the policy is rolled out kinematically on the eval
cores at τ ∈ {0, 0.005, 0.01, 0.015, 0.02} (`policy_learning.validate`).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from ninja_cli.datasets.coreset import CoreSet
from ninja_cli.datasets.models import image_of, write_weights
from ninja_cli.errors import NinjaError
from ninja_cli.geometry.raster import MASK_RULE
from ninja_cli.learning import policy_learning
from ninja_cli.learning.nets.policy import PolicyNet, PolicyNetConfig
from ninja_cli.learning.nets.precision import Precision, described
from ninja_cli.learning.nets.tensorboard import training_log
from ninja_cli.learning.nets.training import fit, resolved
from ninja_cli.learning.settings import PolicySettings
from ninja_cli.store import Dataset, Store, writer
from ninja_cli.store.refs import Ref
from ninja_cli.store.runs import RunDir
from ninja_cli.store.store import find_matching
from stages import Progress

STAGE = "train-policy"


@dataclass(frozen=True)
class PolicySummary:
    ref: str
    seconds: float
    kind: str
    reused: bool
    validation: dict


def run(
    store: Store,
    data_ref: str,
    settings: PolicySettings,
    *,
    device: torch.device,
    resume: bool = True,
    tensorboard: Path | None = None,
    on_step: Progress | None = None,
    before_commit: Callable[[Dataset], None] | None = None,
) -> PolicySummary:
    """`before_commit(staged)` runs between writing the version and publishing it
    (`commit.writer`'s `before_publish`): `roboninja train` waits there for the RL baseline, so
    the adaptive policy trains beside it and still commits last, and evaluates `staged` meanwhile."""
    t0 = time.perf_counter()
    requested = settings.train.precision
    settings = dataclasses.replace(settings, train=resolved(settings.train, device))
    data_ds = store.open(data_ref, expect_kind="policy-data", verify=True)
    parent = next((p for p in data_ds.attrs["parents"] if p["kind"] == "cores"), None)
    if parent is None:
        raise NinjaError(
            f"{data_ds.ref} records no cores parent; regenerate it with `roboninja augment-tolerance`"
        )
    cores_ds = store.open(Ref("cores", version=parent["version"]), verify=True)
    if cores_ds.content_hash != parent["hash"]:
        raise NinjaError(f"{cores_ds.ref} changed since {data_ds.ref} was made from it")
    cores = CoreSet(cores_ds)
    image = image_of(data_ds.attrs)
    kind = data_ds.attrs["kind"]
    net_config = PolicyNetConfig(
        resolution=image.resolution, base_width=settings.base_width, max_width=settings.max_width
    )
    params = {
        "training": asdict(settings.train),
        "val_fraction": settings.val_fraction,
        "net": asdict(net_config),
        "masks": MASK_RULE,
    }
    existing = find_matching(store, "policy", STAGE, params, [data_ds])
    if existing is not None:
        return PolicySummary(existing.ref, 0.0, kind, True, existing.attrs["validation"])
    data = policy_learning.PolicyData.load(data_ds.group, cores)
    train_rows, val_rows = data.split(settings.val_fraction)
    torch.manual_seed(settings.train.seed)
    net = PolicyNet(net_config)
    run_dir = RunDir(store, STAGE, {"data": data_ds.as_parent(), **params})
    checkpoint = run_dir.path / "checkpoint.pt"
    if not resume:
        checkpoint.unlink(missing_ok=True)

    def epoch_done(epoch: int, epochs: int, losses: dict) -> None:
        log.epoch(epoch, {f"loss/{k}": v for k, v in losses.items()})
        if on_step:
            info = f"loss {losses['train']:.4f}" + (f" val {losses['val']:.4f}" if "val" in losses else "")
            on_step(f"{kind} policy epochs", epoch, epochs, info)

    def validate(n: torch.nn.Module) -> float:
        precision = settings.train.precision
        return policy_learning.validation_loss(
            n, data, val_rows, image, cores.scene, device, precision=precision
        )

    with training_log(tensorboard, f"{STAGE}-{run_dir.run_id}") as log:
        history = fit(
            net,
            settings.train,
            policy_learning.batch_maker(data, train_rows, image, cores.scene),
            policy_learning.mse_loss,
            device=device,
            checkpoint=checkpoint,
            validate=validate if len(val_rows) else None,
            on_epoch=epoch_done,
            on_step=(lambda done, total: on_step(f"{kind} policy steps", done, total)) if on_step else None,
        )
        policy = policy_learning.CuttingPolicy(net, image, cores.scene, device, settings.train.precision)
        validation = {
            split: policy_learning.validate(policy, cores, cores.indices(split), cores.scene)
            for split in ("eval", "ood")
            if cores.indices(split)
        }
        log.hparams({"kind": kind, **params}, validation)
    with writer(
        store, "policy", stage=STAGE, params=params, parents=[data_ds], before_publish=before_commit
    ) as w:
        write_weights(w, net.cpu())
        w.array("history/train_loss", np.asarray(history.train_loss, np.float64))
        w.array("history/val_loss", np.asarray(history.val_loss, np.float64))
        w.attrs.update(
            training=asdict(settings.train),
            precision=described(policy.precision, requested, device),
            image=data_ds.attrs["image"],
            kind=kind,
            scene=data_ds.attrs["scene"],
            validation=validation,
            train_seconds=float(np.sum(history.seconds)),
            resumed_from_epoch=history.resumed_from_epoch,
            run={"id": run_dir.run_id, "tensorboard": str(log.folder) if log.folder else None},
        )
    assert w.dataset is not None
    run_dir.remove()
    return PolicySummary(w.dataset.ref, time.perf_counter() - t0, kind, False, validation)


def with_overrides(
    settings: PolicySettings,
    epochs: int | None,
    precision: Precision | None = None,
    seed: int | None = None,
) -> PolicySettings:
    """`seed`: the network's initial weights and the batches' order (the held-out demos do not
    change with it, so seeds differ only in training), recorded in params."""
    changes = {"epochs": epochs, "precision": precision.value if precision else None, "seed": seed}
    train = dataclasses.replace(settings.train, **{k: v for k, v in changes.items() if v is not None})
    return dataclasses.replace(settings, train=train)
