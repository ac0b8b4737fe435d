"""Training data, inference and validation of the cutting policy (paper §III-C).

Every tuple's observation is rendered on the fly from three things kept in memory: the
distance image of its core (computed once per core from the ground-truth mask), its pose (the
knife image) and its τ (the tolerance image). No per-item disk reads.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from ninja_cli import images
from ninja_cli.config import ImageConfig, SceneConfig
from ninja_cli.datasets.coreset import CoreSet
from ninja_cli.evaluation import kinematic
from ninja_cli.learning.nets.layers import folded_for_inference
from ninja_cli.learning.nets.precision import Precision, resolve
from ninja_cli.learning.nets.training import autocast, bf16_pays_off, prepare, to_device
from ninja_cli.objectives import geometric_cut_ratio

VALIDATION_TOLERANCES = (0.0, 0.005, 0.01, 0.015, 0.02)


def distance_images(cores: CoreSet, indices: list[int]) -> torch.Tensor:
    """(n, R, R) distance images of the ground-truth masks of cores `indices`, in that order: the
    covering masks the estimator is trained to predict, so the policy learns on what it will see."""
    return torch.as_tensor(np.stack([images.distance_image(cores.core_mask(i)) for i in indices]))


@dataclass
class PolicyData:
    """A policy-data version in memory: tuples as tensors, one distance image per core used."""

    distance: torch.Tensor  # (n_cores, R, R)
    slot: torch.Tensor  # (N,) row of `distance` for each tuple
    pose: torch.Tensor  # (N, 3) float32
    tolerance: torch.Tensor  # (N,)
    action: torch.Tensor  # (N, 2)
    demo: np.ndarray  # (N,)

    @staticmethod
    def load(group, cores: CoreSet) -> PolicyData:
        core_index = group["data/core_index"][:]
        used, slot = np.unique(core_index, return_inverse=True)
        return PolicyData(
            distance_images(cores, used.tolist()),
            torch.as_tensor(slot),
            torch.as_tensor(group["data/pose"][:], dtype=torch.float32),
            torch.as_tensor(group["data/tolerance"][:], dtype=torch.float32),
            torch.as_tensor(group["data/action"][:], dtype=torch.float32),
            group["data/demo"][:],
        )

    def split(self, val_fraction: float) -> tuple[torch.Tensor, torch.Tensor]:
        """Row indices (train, val), holding out whole demos: the last ⌈fraction·n⌉ of them."""
        demos = np.unique(self.demo)
        n_val = int(np.ceil(val_fraction * len(demos))) if len(demos) >= 5 and val_fraction > 0 else 0
        held = np.isin(self.demo, demos[len(demos) - n_val :]) if n_val else np.zeros(len(self.demo), bool)
        return torch.as_tensor(np.flatnonzero(~held)), torch.as_tensor(np.flatnonzero(held))

    def inputs(
        self, rows: torch.Tensor, image: ImageConfig, scene: SceneConfig
    ) -> tuple[tuple[torch.Tensor, torch.Tensor], torch.Tensor]:
        """((images, state), label actions) of tuples `rows`."""
        x = observe(self.distance[self.slot[rows]], self.pose[rows], self.tolerance[rows], image, scene)
        return x, self.action[rows]


def observe(
    distance: torch.Tensor,
    poses: torch.Tensor,
    tolerance: torch.Tensor,
    image: ImageConfig,
    scene: SceneConfig,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The policy's inputs: (B, 3, R, R) images and the (B, 4) state vector."""
    return (
        images.policy_input(distance.float(), poses.float(), tolerance.float(), image),
        images.policy_state(poses.float(), tolerance.float(), scene),
    )


def batch_maker(data: PolicyData, rows: torch.Tensor, image: ImageConfig, scene: SceneConfig):
    def make_batch(generator: torch.Generator, size: int):
        pick = rows[torch.randint(len(rows), (size,), generator=generator)]
        return data.inputs(pick, image, scene)

    return make_batch


def mse_loss(prediction: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    return nn.functional.mse_loss(prediction, target)


@torch.inference_mode()
def validation_loss(
    net: nn.Module,
    data: PolicyData,
    rows: torch.Tensor,
    image: ImageConfig,
    scene: SceneConfig,
    device: torch.device,
    max_rows: int = 2048,
    precision: Precision | str = Precision.auto,
) -> float:
    """Mean MSE over (at most `max_rows`, evenly spaced) held-out rows: no randomness."""
    if len(rows) > max_rows:
        rows = rows[torch.linspace(0, len(rows) - 1, max_rows).long()]
    total, bf16 = 0.0, resolve(precision, device) is Precision.bf16
    for start in range(0, len(rows), 512):
        x, y = data.inputs(rows[start : start + 512], image, scene)
        with autocast(device, bf16):
            pred = net(*to_device(x, device, torch.channels_last))
        total += float(nn.functional.mse_loss(pred.float().cpu(), y, reduction="sum")) / 2
    return total / max(1, len(rows))


class CuttingPolicy:
    """A trained policy network and its image window: observation parts in, (θ_k, θ_v) out."""

    def __init__(
        self,
        net: nn.Module,
        image: ImageConfig,
        scene: SceneConfig,
        device: torch.device | str = "cpu",
        precision: Precision | str = Precision.auto,
    ) -> None:
        self.net = prepare(folded_for_inference(net), torch.device(device), channels_last=True)
        self.image = image
        self.scene = scene
        self.device = torch.device(device)
        self.precision = resolve(precision, self.device)  # bf16: at the sizes it pays (`bf16_pays_off`)

    @torch.inference_mode()
    def act(self, distance: torch.Tensor, poses: torch.Tensor, tolerance: torch.Tensor) -> torch.Tensor:
        """(B, R, R) distance images, (B, 3) poses, (B,) τ → (B, 2) actions, radians (float32)."""
        x = observe(distance, poses, tolerance, self.image, self.scene)
        bf16 = self.precision is Precision.bf16 and bf16_pays_off(self.image, len(poses))
        with autocast(self.device, bf16):
            out = self.net(*to_device(x, self.device, torch.channels_last))
        return out.float().cpu()


def validate(
    policy: CuttingPolicy,
    cores: CoreSet,
    indices: list[int],
    scene: SceneConfig,
    tolerances: tuple[float, ...] = VALIDATION_TOLERANCES,
    max_steps: int = 60,
) -> dict[str, dict[str, float]]:
    """Roll the policy out kinematically on each core (ground-truth core, no retractions) at each
    τ; per τ: the fraction of cores never touched by the blade, the mean geometric cut ratio and
    the mean smallest blade-core distance in mm."""
    if not indices:
        return {}
    dist = distance_images(cores, indices)
    n, m = len(indices), len(tolerances)
    poses, steps = kinematic.rollout(
        policy.act,
        dist.repeat(m, 1, 1),
        torch.tensor(tolerances, dtype=torch.float32).repeat_interleave(n),
        scene,
        max_steps,
    )
    mm = 1000.0 * scene.meters_per_unit
    out: dict[str, dict[str, float]] = {}
    for j, tau in enumerate(tolerances):
        free, cut, gap = [], [], []
        for i, core in enumerate(indices):
            path = poses[j * n + i, : steps[j * n + i] + 1]
            contour = cores.contour(core)
            free.append(not kinematic.swept_collisions(path, contour, scene).any())
            cut.append(geometric_cut_ratio(path, contour, scene))
            gap.append(kinematic.clearance(path, contour, scene) * mm)
        out[f"{tau:g}"] = {
            "collision_free": float(np.mean(free)),
            "cut_geometric": float(np.mean(cut)),
            "mean_clearance_mm": float(np.mean(gap)),
        }
    return out
