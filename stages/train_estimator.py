"""Stage train-estimator: cores → an `estimator` version (U-Net, collision map → core mask).

Trains on the train split, optionally complemented by `extra_cores` more cores drawn fresh. With
`shapes="spline3"` they come from the train split's own generator (its random streams continued
past its last index: new cores of the same distribution, never eval or OOD ones). With
`shapes="broad"` three in four of them do and every fourth comes from `shapes.BROAD_FAMILY` (5- and 6-knot
splines, free-floating blobs and 5-8-gons: no OOD generator), so the U-Net stops assuming every
core is a 3-knot spline on the back wall. With `contacts="rollout"` half of the samples take their
points from where rolled-out cuts met the core (`contact_rollouts`) instead of the touchable
contour. Eval and OOD cores are only measured, on both kinds of points. Checkpoints every
epoch in the run area; rerunning resumes.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from ninja_cli import images
from ninja_cli.config import CoresConfig, ImageConfig, to_params
from ninja_cli.datasets.coreset import CoreSet
from ninja_cli.datasets.models import write_weights
from ninja_cli.errors import NinjaError
from ninja_cli.geometry.generate import generate_core
from ninja_cli.geometry.polygon import CoreGeometryError, validate_core
from ninja_cli.geometry.raster import MASK_RULE
from ninja_cli.geometry.shapes import BROAD_FAMILY, IN_DISTRIBUTION, make_shape
from ninja_cli.learning import estimation
from ninja_cli.learning.nets.precision import Precision, described
from ninja_cli.learning.nets.tensorboard import training_log
from ninja_cli.learning.nets.training import fit, resolved
from ninja_cli.learning.nets.unet import UNet, UNetConfig
from ninja_cli.learning.settings import EstimatorSettings
from ninja_cli.store import Store, writer
from ninja_cli.store.runs import RunDir
from ninja_cli.store.store import find_matching
from stages import Progress

STAGE = "train-estimator"


ROLLOUT_SHARE = 0.5  # with contacts="rollout", the share of samples whose points are rolled out


@dataclass(frozen=True)
class EstimatorSummary:
    ref: str
    seconds: float
    reused: bool
    metrics: dict


BROAD_STREAM = 1_000_003  # the broad family's random streams: apart from every gen-cores split's
BROAD_EVERY = 4  # one extra core in 4 is broad: at 1 in 2 the estimate before any contact shrank
# (eval IoU@0 0.87 → 0.69) and every method but NN cut worse in closed loop


def broad_core(seed: int, index: int, samples: int, scene) -> np.ndarray:
    """The `index`-th extra core of the broad family (every BROAD_EVERY-th index; the others are the
    caller's in-distribution cores), cycling through BROAD_FAMILY; an invalid draw is redrawn."""
    category = BROAD_FAMILY[(index // BROAD_EVERY) % len(BROAD_FAMILY)]
    for attempt in range(100):
        rng = np.random.default_rng([seed, BROAD_STREAM, index, attempt])
        try:
            return validate_core(make_shape(category, rng, samples).contour, scene)
        except CoreGeometryError:
            continue
    raise NinjaError(f"could not draw a valid {category} core (index {index})")


def shape_params(shapes: str) -> dict:
    """The extra cores' family as params: a change of its mix or categories retrains."""
    if shapes == "spline3":
        return {"family": shapes}
    return {"family": shapes, "every": BROAD_EVERY, "categories": list(BROAD_FAMILY)}


def _extra_pool_cores(cores: CoreSet, n: int, shapes: str = "spline3") -> list[np.ndarray]:
    params = cores.dataset.attrs["params"].get("cores")
    if params is None:
        raise NinjaError(f"{cores.dataset.ref} was not made by gen-cores; --extra-cores needs its generator")
    config = CoresConfig(
        n_train=params["n_train"],
        n_eval=params["n_eval"],
        n_ood=params["n_ood"],
        contour_samples=params["contour_samples"],
        seed=params["seed"],
        image=cores.image,
    )
    start = config.n_train
    if shapes == "spline3":
        return [
            generate_core(config, cores.scene, "train", IN_DISTRIBUTION, start + j).contour for j in range(n)
        ]
    out, spline = [], start
    for j in range(n):
        if j % BROAD_EVERY == BROAD_EVERY - 1:
            out.append(broad_core(config.seed, j, config.contour_samples, cores.scene))
        else:
            out.append(generate_core(config, cores.scene, "train", IN_DISTRIBUTION, spline).contour)
            spline += 1
    return out


def contact_params(contacts: str) -> dict:
    """The points' source as params; absent for the contour, so versions made before there was a
    choice still match."""
    if contacts == "contour":
        return {}
    from ninja_cli.learning import contact_rollouts as cr

    return {
        "contacts": {
            "source": contacts,
            "share": ROLLOUT_SHARE,
            "paths": cr.PATHS_PER_CORE,
            "look_ahead_rows": cr.LOOK_AHEAD,
            "wobble": cr.WOBBLE,
            "max_travel": cr.MAX_TRAVEL,
            "loop": to_params(cr.LOOP),  # the retraction, tolerance raise and collision limit
        }
    }


def build_train_pool(
    cores: CoreSet, extra: int, shapes: str = "spline3", rollout_seed: int | None = None
) -> estimation.CorePool:
    contours = [cores.contour(i) for i in cores.train_indices()]
    contours += _extra_pool_cores(cores, extra, shapes) if extra else []
    return estimation.build_pool(contours, cores.image, cores.scene, rollout_seed)


METRICS_SEED = 0  # the measured splits' rolled-out contacts: one stream for every estimator


def split_pool(cores: CoreSet, split: str) -> estimation.CorePool | None:
    idx = cores.indices(split)
    if not idx:
        return None
    return estimation.build_pool([cores.contour(i) for i in idx], cores.image, cores.scene, METRICS_SEED)


VALIDATION_BATCH = 64  # samples of the eval cores, drawn once: the logged curve's validation set


def validation_batch(cores: CoreSet, rollout_share: float) -> tuple[torch.Tensor, torch.Tensor] | None:
    """A fixed batch of the eval cores (as training draws them), for the logged validation
    curve; its own generator, so the training batches and weights stay what they were."""
    pool = split_pool(cores, "eval")
    if pool is None:
        return None
    make = estimation.batch_maker(pool, cores.image, rollout_share)
    return make(torch.Generator().manual_seed(METRICS_SEED), VALIDATION_BATCH)


def validation_scores(
    net: torch.nn.Module, batch: tuple[torch.Tensor, torch.Tensor], core_weight: float, device: torch.device
) -> tuple[float, float]:
    """(weighted BCE, mean IoU of the S_thr mask) of `net` on a validation batch, float32."""
    maps, masks = (t.to(device) for t in batch)
    logits = net(maps).float()
    loss = float(estimation.bce_loss(logits, masks, core_weight))
    pred = images.core_from_probability(torch.sigmoid(logits)[:, 0].cpu().numpy())
    return loss, float(estimation.iou(pred, masks[:, 0].cpu().numpy() > 0.5).mean())


def measure(estimator: estimation.Estimator, cores: CoreSet, prior: torch.Tensor) -> dict:
    """The --json metrics: eval and OOD at k ∈ {0, 3, 5, 9}, and the prior's on the same cores,
    from touchable contour points; under "rollout" the same from rolled-out contacts."""
    metrics: dict = {"prior": {}, "rollout": {}}
    for split in ("eval", "ood"):
        pool = split_pool(cores, split)
        if pool is None:
            continue
        metrics[split] = estimation.evaluate(estimator, pool, cores.scene)
        metrics["prior"][split] = estimation.evaluate(estimator, pool, cores.scene, prior=prior)
        metrics["rollout"][split] = estimation.evaluate(estimator, pool, cores.scene, rollout=True)
    return metrics


def run(
    store: Store,
    cores_ref: str,
    settings: EstimatorSettings,
    *,
    device: torch.device,
    resume: bool = True,
    tensorboard: Path | None = None,
    on_step: Progress | None = None,
) -> EstimatorSummary:
    t0 = time.perf_counter()
    requested = settings.train.precision
    settings = dataclasses.replace(settings, train=resolved(settings.train, device))
    cores_ds = store.open(cores_ref, expect_kind="cores", verify=True)
    cores = CoreSet(cores_ds)
    cores.train_indices()  # a user error, before any work, for sets without one
    image: ImageConfig = cores.image
    net_config = UNetConfig(
        resolution=image.resolution, base_width=settings.base_width, max_width=settings.max_width
    )
    params = {
        "training": asdict(settings.train),
        "extra_cores": settings.extra_cores,
        "shapes": shape_params(settings.shapes),
        "core_weight": settings.core_weight,
        **contact_params(settings.contacts),
        "net": asdict(net_config),
        "targets": MASK_RULE,
    }
    existing = find_matching(store, "estimator", STAGE, params, [cores_ds])
    if existing is not None:
        return EstimatorSummary(existing.ref, 0.0, True, existing.attrs["metrics"])
    torch.manual_seed(settings.train.seed)
    net = UNet(net_config)
    rollout = settings.contacts == "rollout"
    pool = build_train_pool(
        cores, settings.extra_cores, settings.shapes, settings.train.seed if rollout else None
    )
    run_dir = RunDir(store, STAGE, {"cores": cores_ds.as_parent(), **params})
    checkpoint = run_dir.path / "checkpoint.pt"
    if not resume:
        checkpoint.unlink(missing_ok=True)

    validation = validation_batch(cores, ROLLOUT_SHARE if rollout else 0.0) if tensorboard else None
    scores: dict[str, float] = {}

    def validate(n: torch.nn.Module) -> float:
        assert validation is not None
        loss, scores["iou/val"] = validation_scores(n, validation, settings.core_weight, device)
        return loss

    def epoch_done(epoch: int, epochs: int, losses: dict) -> None:
        log.epoch(epoch, {f"loss/{k}": v for k, v in losses.items()} | scores)
        if on_step:
            on_step("estimator epochs", epoch, epochs, f"loss {losses['train']:.4f}")

    with training_log(tensorboard, f"{STAGE}-{run_dir.run_id}") as log:
        history = fit(
            net,
            settings.train,
            estimation.batch_maker(pool, image, ROLLOUT_SHARE if rollout else 0.0),
            functools.partial(estimation.bce_loss, core_weight=settings.core_weight),
            device=device,
            checkpoint=checkpoint,
            validate=validate if validation is not None else None,
            on_epoch=epoch_done,
            on_step=(lambda done, total: on_step("estimator steps", done, total)) if on_step else None,
        )
        estimator = estimation.Estimator(net, image, device, settings.train.precision)
        prior = pool.masks.mean(0)
        metrics = measure(estimator, cores, prior)
        log.hparams(params, metrics)
    with writer(store, "estimator", stage=STAGE, params=params, parents=[cores_ds]) as w:
        write_weights(w, net.cpu())
        w.array("history/train_loss", np.asarray(history.train_loss, np.float64))
        w.array("prior/p_core", prior.numpy().astype(np.float32))
        w.attrs.update(
            training=asdict(settings.train),
            precision=described(estimator.precision, requested, device),
            image=asdict(image),
            metrics=metrics,
            extra_cores=settings.extra_cores,
            shapes=settings.shapes,
            train_seconds=float(np.sum(history.seconds)),
            resumed_from_epoch=history.resumed_from_epoch,
            run={"id": run_dir.run_id, "tensorboard": str(log.folder) if log.folder else None},
        )
    assert w.dataset is not None
    run_dir.remove()
    return EstimatorSummary(w.dataset.ref, time.perf_counter() - t0, False, metrics)


def with_overrides(
    settings: EstimatorSettings,
    epochs: int | None,
    extra_cores: int | None,
    precision: Precision | None = None,
    shapes: str | None = None,
    core_weight: float | None = None,
    contacts: str | None = None,
) -> EstimatorSettings:
    changes = {"epochs": epochs, "precision": precision.value if precision else None}
    train = dataclasses.replace(settings.train, **{k: v for k, v in changes.items() if v is not None})
    return dataclasses.replace(
        settings,
        train=train,
        extra_cores=settings.extra_cores if extra_cores is None else extra_cores,
        shapes=settings.shapes if shapes is None else shapes,
        core_weight=settings.core_weight if core_weight is None else core_weight,
        contacts=settings.contacts if contacts is None else contacts,
    )
