"""The SAC networks: a small CNN over the policy's 3-channel float image, then SB3's MLP heads.

SB3's NatureCNN expects uint8 pixels (it divides by 255 and has 8×8 stride-4 filters sized for
84 px Atari frames); our observation is float, of order 1 per channel, at 32–64 px. The
extractor halves the resolution down to 4 px as our supervised policy's encoder does
(`nets.policy`), but with one strided 4×4 convolution per halving, from 8 channels up to 32,
and no full-resolution layer: a SAC gradient step runs the CNN forward five times and back
twice, and with 16–64 channels and a first 3×3 layer at full resolution one step (batch 128,
64 px, one CPU thread) took 1.5 s, now 0.13 s. No BatchNorm: its batch statistics would drift
with SAC's replay data.

The architecture is stored as plain data (`SACNetConfig`), so a committed policy is rebuilt
from its attributes and one array per `SACPolicy.state_dict()` tensor, never from SB3's
cloudpickled zip. `roboninja data export` writes the same tensors as `model.safetensors` beside
a config.json (`hub_config`), and `load_sac` puts them into a fresh SB3 `SAC`.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import gymnasium
import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3 import SAC
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from stable_baselines3.sac.policies import SACPolicy
from torch import nn

from ninja_cli import images
from ninja_cli.config import ImageConfig
from ninja_cli.datasets.models import RL_ARCHITECTURE as ARCHITECTURE
from ninja_cli.errors import InputFileError, NinjaError
from ninja_cli.learning.nets.hub import CONFIG_FILE, WEIGHTS_FILE, check_config, input_constants, read_config
from ninja_cli.learning.nets.layers import widths

ACTION_SCALE = math.pi / 2  # a ∈ [−1, 1]² ↦ (θ_k, θ_v) = a·π/2: the demos' range (trajopt's 1.57)
SAC_ARGUMENTS = (  # the RLSettings that are SB3 SAC's own keyword arguments
    "learning_rate",
    "buffer_size",
    "learning_starts",
    "batch_size",
    "tau",
    "gamma",
    "train_freq",
    "gradient_steps",
)


@dataclass(frozen=True)
class SACNetConfig:
    resolution: int = 64
    features_dim: int = 128
    base_width: int = 8
    max_width: int = 32
    net_arch: tuple[int, ...] = (256, 256)  # hidden layers of the actor and of each critic

    def __post_init__(self) -> None:
        if self.resolution < 8 or self.resolution & (self.resolution - 1):
            raise ValueError(f"RL image resolution must be a power of two ≥ 8, got {self.resolution}")


def observation_space(resolution: int) -> spaces.Box:
    """[distance image, knife image, tolerance image] with each channel's exact range."""
    low = np.zeros((3, resolution, resolution), np.float32)
    high = np.ones((3, resolution, resolution), np.float32)
    low[0], high[0] = -images.DISTANCE_CLIP, images.DISTANCE_CLIP
    return spaces.Box(low, high, dtype=np.float32)


def action_space() -> spaces.Box:
    """Normalized (θ_k, θ_v); see ACTION_SCALE."""
    return spaces.Box(-1.0, 1.0, (2,), np.float32)


class ImageExtractor(BaseFeaturesExtractor):
    """3 × R × R float images → `features_dim` features; see the module docstring."""

    def __init__(
        self,
        observation_space: spaces.Box,
        features_dim: int = 128,
        base_width: int = 8,
        max_width: int = 32,
    ) -> None:
        super().__init__(observation_space, features_dim)
        channels, resolution, _ = observation_space.shape
        depth = round(math.log2(resolution / 4))
        w = widths(base_width, depth - 1, max_width)
        layers: list[nn.Module] = []
        for c_in, c_out in zip([channels, *w[:-1]], w, strict=True):
            layers += [nn.Conv2d(c_in, c_out, 4, stride=2, padding=1), nn.ReLU()]
        layers += [nn.Flatten(), nn.Linear(w[-1] * 16, features_dim), nn.ReLU()]
        self.net = nn.Sequential(*layers)

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        return self.net(observations)


def policy_kwargs(config: SACNetConfig) -> dict[str, Any]:
    """The keyword arguments SB3's SAC passes to `SACPolicy` for this architecture."""
    return {
        "net_arch": list(config.net_arch),
        "features_extractor_class": ImageExtractor,
        "features_extractor_kwargs": {
            "features_dim": config.features_dim,
            "base_width": config.base_width,
            "max_width": config.max_width,
        },
        "normalize_images": False,
    }


def architecture(config: SACNetConfig) -> dict[str, Any]:
    """The `architecture` attribute of a committed RL policy."""
    return {"name": ARCHITECTURE, "config": asdict(config)}


def config_from(architecture_attr: dict[str, Any]) -> SACNetConfig:
    raw = dict(architecture_attr["config"])
    raw["net_arch"] = tuple(raw["net_arch"])
    return SACNetConfig(**raw)


def build_policy(config: SACNetConfig) -> SACPolicy:
    """A fresh `SACPolicy` with the same tensors as the one SAC trained (no optimizer is used)."""
    return SACPolicy(
        observation_space(config.resolution), action_space(), lambda _: 0.0, **policy_kwargs(config)
    )


def hub_config(config: SACNetConfig) -> dict[str, Any]:
    """The config.json of an exported RL policy, without the store's lineage (`models.export`)."""
    r = config.resolution
    return {
        "roboninja_kind": "policy",
        "architecture": ARCHITECTURE,
        "config": asdict(config),
        "input_constants": input_constants(),
        "input_features": {
            "observation": {
                "shape": [3, r, r],
                "dtype": "float32",
                "channels": [
                    "signed distance to the estimated core mask in image widths, clipped to ±distance_clip",
                    "knife image (knife_image)",
                    "tolerance image: always 0 (the RL baseline has no tolerance input)",
                ],
            }
        },
        "output_features": {
            "action": {"shape": [2], "dtype": "float32", "names": ["theta_k", "theta_v"], "range": [-1, 1]}
        },
        "action_scale": ACTION_SCALE,
        "sb3": {"algorithm": "SAC", "policy": "SACPolicy", "extractor": f"{__name__}.ImageExtractor"},
    }


class SpacesOnly(gymnasium.Env):
    """An env that only declares the policy's spaces: SB3 builds a SAC from an env, and acting on
    observations made elsewhere needs nothing more from it."""

    def __init__(self, resolution: int) -> None:
        super().__init__()
        self.observation_space = observation_space(resolution)
        self.action_space = action_space()


def load_sac(folder: Path | str, env: gymnasium.Env | None = None, **sac_kwargs: Any) -> SAC:
    """A fresh stable-baselines3 `SAC` holding an exported RL policy's weights (actor, critics and
    target critics), its input constants checked. `model.predict(obs, deterministic=True)` acts:
    obs (3, r, r) float32, action in [−1, 1]², times `ACTION_SCALE` = (θ_k, θ_v) in radians.

    Without `env` the model gets `SpacesOnly` and a replay buffer of one, enough to act; pass an
    env with the same spaces to train on. SAC's keyword arguments default to the exported
    training's (config.json's `sac`) and `sac_kwargs` override them."""
    from safetensors.torch import load_file

    folder = Path(folder)
    config = read_config(folder)
    check_config(config, "policy", ARCHITECTURE, str(folder / CONFIG_FILE))
    try:
        net = config_from(config)
    except (KeyError, TypeError, ValueError) as e:
        raise InputFileError(f"{folder / CONFIG_FILE}: a bad SAC network config ({e})") from None
    kwargs = {k: v for k, v in config.get("sac", {}).items() if k in SAC_ARGUMENTS}
    if env is None:
        env, kwargs["buffer_size"], kwargs["learning_starts"] = SpacesOnly(net.resolution), 1, 0
    model = SAC(SACPolicy, env, policy_kwargs=policy_kwargs(net), **(kwargs | sac_kwargs))
    try:
        state = load_file(str(folder / WEIGHTS_FILE))
        model.policy.load_state_dict(state)
    except (OSError, RuntimeError) as e:
        raise InputFileError(f"{folder / WEIGHTS_FILE}: not this policy's weights ({e})") from None
    model.policy.set_training_mode(False)
    return model


def resolution_for(image: ImageConfig, most: int) -> int:
    """The RL policy's image size: the cores', pooled down to at most `most` pixels."""
    r = min(image.resolution, most)
    if image.resolution % r or r & (r - 1) or r < 8:
        raise NinjaError(
            f"the RL policy needs images of a power of two ≥ 8 px, these cores have {image.resolution}"
        )
    return r


def observe(distance: torch.Tensor, poses: np.ndarray, image: ImageConfig, resolution: int) -> torch.Tensor:
    """(B, 3, r, r) float32 observations, τ = 0, from distance images (B, R, R) in `image`'s
    window and poses (B, 3); r = `resolution` divides R, the distance image is average-pooled."""
    p = torch.as_tensor(np.asarray(poses), dtype=torch.float32)
    d = distance.float()
    if resolution != image.resolution:
        d = nn.functional.avg_pool2d(d[:, None], image.resolution // resolution)[:, 0]
        image = dataclasses.replace(image, resolution=resolution)
    return images.policy_input(d, p, torch.zeros(len(p)), image)
