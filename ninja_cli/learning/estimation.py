"""State estimation (paper §III-B): training data, metrics and inference around the U-Net.

Training samples are synthesized in memory: a core, k ∈ [0, 9] points drawn without
replacement from the part of its contour a knife can touch (`images.touchable_points`) or from
where rolled-out cuts met it (`contact_rollouts`), their collision map as input and the core mask
as target. Metrics are measured on the core region (not on free space): IoU at the paper's
S_thr, and how far the estimated front of the core is from the true one, row by row over the
block's height, in millimetres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from ninja_cli import images
from ninja_cli.config import ImageConfig, SceneConfig
from ninja_cli.geometry.raster import covering_mask, pixel_centres
from ninja_cli.learning import contact_rollouts
from ninja_cli.learning.nets.layers import folded_for_inference
from ninja_cli.learning.nets.precision import Precision, resolve
from ninja_cli.learning.nets.training import autocast, prepare

ROLLOUT_STREAM = 7_919  # the rolled-out contacts' random stream, apart from the training's
MAX_POINTS = 9  # k ∈ [0, 9] collision points per sample (the paper's range)
POINTS_PER_CORE = 256  # touchable contour points kept per core to draw from
METRIC_KS = (0, 3, 5, 9)


@dataclass
class CorePool:
    """Masks (n, R, R), touchable contour points (n, P, 2) and, where rolled out, the contacts of
    cutting paths (n, P, 2), the first `rollout_count` (n,) of each core's valid."""

    masks: torch.Tensor
    points: torch.Tensor
    rollout: torch.Tensor | None = None
    rollout_count: torch.Tensor | None = None

    def __len__(self) -> int:
        return self.masks.shape[0]


def build_pool(
    contours: list[np.ndarray], image: ImageConfig, scene: SceneConfig, rollout_seed: int | None = None
) -> CorePool:
    """Targets are covering masks (`raster.covering_mask`): the pixel of every contact is core.
    With `rollout_seed` the pool also holds contacts of rolled-out cuts (`contact_rollouts`)."""
    pool = CorePool(
        torch.as_tensor(np.stack([covering_mask(c, image) for c in contours]), dtype=torch.float32),
        torch.as_tensor(
            np.stack([images.touchable_points(c, scene, POINTS_PER_CORE) for c in contours]),
            dtype=torch.float32,
        ),
    )
    if rollout_seed is None:
        return pool
    rng = np.random.default_rng([rollout_seed, ROLLOUT_STREAM])
    found = contact_rollouts.rollout_contacts(contours, scene, rng)
    points = np.zeros((len(contours), POINTS_PER_CORE, 2), np.float32)
    count = np.zeros(len(contours), np.int64)
    for i, contacts in enumerate(found):
        if len(contacts) > POINTS_PER_CORE:
            contacts = contacts[rng.choice(len(contacts), POINTS_PER_CORE, replace=False)]
        points[i, : len(contacts)], count[i] = contacts, len(contacts)
    pool.rollout, pool.rollout_count = torch.as_tensor(points), torch.as_tensor(count)
    return pool


def sample_points(
    pool: CorePool,
    core: torch.Tensor,
    k: torch.Tensor,
    generator: torch.Generator,
    rollout: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, MAX_POINTS, 2) collision points of cores `core` (B,), the first k (B,) of them valid:
    drawn from the touchable contour, or where `rollout` (B,) bool from the rolled-out contacts
    (fewer than k when a core has fewer)."""
    keys = torch.rand(len(core), POINTS_PER_CORE, generator=generator)
    pick = keys.argsort(1)[:, :MAX_POINTS]
    points = pool.points[core[:, None], pick]
    valid = torch.arange(MAX_POINTS)[None] < k[:, None]
    if rollout is None or pool.rollout is None or not rollout.any():
        return points, valid
    count = pool.rollout_count[core]
    keys = torch.where(torch.arange(POINTS_PER_CORE)[None] < count[:, None], keys, 2.0)
    pick = keys.argsort(1)[:, :MAX_POINTS]
    from_rollout = pool.rollout[core[:, None], pick]
    use = rollout & (count > 0)
    points = torch.where(use[:, None, None], from_rollout, points)
    valid = torch.where(use[:, None], valid & (torch.arange(MAX_POINTS)[None] < count[:, None]), valid)
    return points, valid


def batch_maker(pool: CorePool, image: ImageConfig, rollout_share: float = 0.0):
    """`make_batch(generator, size)` → (collision maps (B, 1, R, R), core masks (B, 1, R, R));
    a `rollout_share` of the samples take their points from the pool's rolled-out contacts."""

    def make_batch(generator: torch.Generator, size: int) -> tuple[torch.Tensor, torch.Tensor]:
        core = torch.randint(len(pool), (size,), generator=generator)
        k = torch.randint(MAX_POINTS + 1, (size,), generator=generator)
        rollout = torch.rand(size, generator=generator) < rollout_share if rollout_share else None
        points, valid = sample_points(pool, core, k, generator, rollout)
        return images.collision_maps(points, valid, image)[:, None], pool.masks[core][:, None]

    return make_batch


def bce_loss(logits: torch.Tensor, target: torch.Tensor, core_weight: float = 1.0) -> torch.Tensor:
    """BCE with core pixels weighted `core_weight` (pos_weight). A mask is core only where
    P(core) ≥ 1 − S_thr = 0.7, so an unweighted estimator leaves out every pixel it is less
    sure of and under-covers; a weight w moves that boundary to the pixels whose unweighted odds
    of core are 7 / (3 w) (w = 2: P ≈ 0.54)."""
    weight = None if core_weight == 1.0 else torch.tensor(core_weight, device=logits.device)
    return nn.functional.binary_cross_entropy_with_logits(logits, target, pos_weight=weight)


class Estimator:
    """A trained U-Net and the image window it reads: collision maps in, P(core) out."""

    def __init__(
        self,
        net: nn.Module,
        image: ImageConfig,
        device: torch.device | str = "cpu",
        precision: Precision | str = Precision.auto,
    ) -> None:
        self.net = prepare(folded_for_inference(net), torch.device(device), channels_last=True)
        self.image = image
        self.device = torch.device(device)
        # where bf16 has units it was measured faster at 64 px too (batch 1: 1.8 vs 2.8 ms)
        self.precision = resolve(precision, self.device)

    @torch.inference_mode()
    def probability(self, maps: torch.Tensor) -> torch.Tensor:
        """(B, R, R) collision maps → (B, R, R) P(core), float32."""
        x = maps[:, None].to(self.device).contiguous(memory_format=torch.channels_last)
        with autocast(self.device, self.precision is Precision.bf16):
            logits = self.net(x)
        return torch.sigmoid(logits.float())[:, 0]

    def estimate(self, points: np.ndarray, threshold: float = images.CORE_THRESHOLD) -> np.ndarray:
        """The estimated core mask (R, R) bool from collision points (k, 2) in scene units."""
        maps = torch.as_tensor(images.collision_map(points, self.image))[None]
        p = self.probability(maps)[0].cpu().numpy()
        return images.core_from_probability(p, threshold)


def iou(pred: np.ndarray, true: np.ndarray) -> np.ndarray:
    """Core-region IoU per sample of (B, R, R) boolean masks; 1 when both are empty."""
    inter = np.logical_and(pred, true).sum((1, 2))
    union = np.logical_or(pred, true).sum((1, 2))
    return np.where(union > 0, inter / np.maximum(union, 1), 1.0)


def front_offsets(pred: np.ndarray, true: np.ndarray, image: ImageConfig, scene: SceneConfig) -> np.ndarray:
    """(B, rows) x_front(pred) − x_front(true) over the image rows inside the block's height,
    scene units. A row's front is its leftmost core pixel's centre; a row without core has its
    front at the block's back face (the knife may cut all the way through there). Positive: the
    estimate's front lies behind the true one, so a path planned along it cuts into the core."""
    x, y = pixel_centres(image)
    rows = (y[:, 0] >= scene.meat_lower[1]) & (y[:, 0] <= scene.meat_upper[1])
    xs = x[0]

    def front(masks: np.ndarray) -> np.ndarray:
        m = masks[:, rows]
        return np.where(m.any(-1), xs[np.argmax(m, -1)], scene.meat_upper[0])

    return front(pred) - front(true)


def evaluate(
    estimator: Estimator,
    pool: CorePool,
    scene: SceneConfig,
    *,
    prior: torch.Tensor | None = None,
    ks: tuple[int, ...] = METRIC_KS,
    draws: int = 8,
    seed: int = 0,
    threshold: float = images.CORE_THRESHOLD,
    rollout: bool = False,
) -> dict[str, dict[str, float]]:
    """{"iou": {k: …}, "front_error_mm": {k: …}, "under_cover_mm": {k: …}} over every core ×
    `draws` draws of k points. The under-cover is the mean positive front offset, the unsafe half
    of the front error: an estimator can lower the front error by trading over-cover (lost
    yield) for under-cover (collisions), as the broad family did (docs/benchmarks.md).

    With `prior` (a P(core) image) the estimate ignores the points: what one knows with no
    collision at all, the bar an estimator must clear. With `rollout` the points are the pool's
    rolled-out contacts, where the closed loop's knives meet the cores.
    """
    generator = torch.Generator().manual_seed(seed)
    mm = 1000.0 * scene.meters_per_unit
    out: dict[str, dict[str, float]] = {"iou": {}, "front_error_mm": {}, "under_cover_mm": {}}
    true = pool.masks.numpy() > 0.5
    empty: torch.Tensor | None = None  # P(core) of k = 0: every draw feeds the same empty maps
    for k in ks:
        ious, fronts, unders = [], [], []
        for _ in range(draws):
            core = torch.arange(len(pool))
            from_rollout = torch.full((len(pool),), rollout)
            points, valid = sample_points(pool, core, torch.full((len(pool),), k), generator, from_rollout)
            if prior is not None:
                p = prior[None].expand(len(pool), -1, -1)
            elif k == 0 and empty is not None:
                p = empty
            else:
                p = estimator.probability(images.collision_maps(points, valid, estimator.image))
                if k == 0:
                    empty = p
            pred = images.core_from_probability(p.cpu().numpy(), threshold)
            ious.append(iou(pred, true))
            offsets = front_offsets(pred, true, estimator.image, scene) * mm
            fronts.append(np.abs(offsets).mean(1))
            unders.append(np.clip(offsets, 0.0, None).mean(1))
        out["iou"][str(k)] = float(np.mean(ious))
        out["front_error_mm"][str(k)] = float(np.mean(fronts))
        out["under_cover_mm"][str(k)] = float(np.mean(unders))
    return out
