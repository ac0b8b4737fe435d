"""Models are datasets: weights as named arrays, the architecture in attributes, no pickles.

A committed `estimator` or `policy` version holds one array per state_dict tensor under
`weights/` and the network's config in `attrs["architecture"]`; loading rebuilds the network
from that config and copies the arrays in, so nothing is ever unpickled. For sharing, the same
weights go out in the layout robot-learning users expect (LeRobot's): `model.safetensors` plus
`config.json`, and come back in from it.
"""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from ninja_cli import __version__
from ninja_cli.config import ImageConfig
from ninja_cli.errors import CorruptDataError, InputFileError, NinjaError, SchemaError
from ninja_cli.learning.nets.policy import PolicyNet, PolicyNetConfig
from ninja_cli.learning.nets.unet import UNet, UNetConfig
from ninja_cli.store.commit import DatasetWriter
from ninja_cli.store.hashing import values_digest
from ninja_cli.store.store import Dataset

ARCHITECTURES: dict[str, tuple[type, type]] = {
    "unet": (UNet, UNetConfig),
    "policy_cnn": (PolicyNet, PolicyNetConfig),
}
RL_ARCHITECTURE = "sb3_sac"  # rebuilt by methods.rl, not here: plots and export take the others
MODEL_KINDS = ("estimator", "policy")
CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"


def architecture_of(net: nn.Module) -> dict[str, Any]:
    for name, (cls, _) in ARCHITECTURES.items():
        if isinstance(net, cls):
            return {"name": name, "config": asdict(net.config)}
    raise TypeError(f"no stored architecture for {type(net).__name__}")


def build(architecture: dict[str, Any]) -> nn.Module:
    """A fresh network from an `architecture` attribute; a clear error for unknown ones."""
    name = architecture.get("name")
    if name not in ARCHITECTURES:
        raise SchemaError(f"unknown architecture {name!r}; known: {', '.join(ARCHITECTURES)}")
    cls, config_cls = ARCHITECTURES[name]
    try:
        return cls(config_cls(**architecture["config"]))
    except (TypeError, ValueError) as e:
        raise SchemaError(f"architecture {name!r} has a bad config: {e}") from None


def write_weights(w: DatasetWriter, net: nn.Module) -> None:
    """One array per state_dict tensor, and the architecture and tensor names in attributes."""
    state = net.state_dict()
    for name, tensor in state.items():
        w.array(f"weights/{name}", tensor.detach().cpu().numpy(), compress=False)
    w.attrs.update(architecture=architecture_of(net), tensors=list(state))


def _load_state(net: nn.Module, state: dict[str, np.ndarray], where: str) -> nn.Module:
    expected = net.state_dict()
    missing = [k for k in expected if k not in state]
    if missing:
        raise SchemaError(f"{where}: missing weight tensor(s) {', '.join(missing[:3])}")
    loaded = {}
    for key, ref in expected.items():
        value = torch.as_tensor(np.asarray(state[key]))
        if tuple(value.shape) != tuple(ref.shape):
            raise SchemaError(
                f"{where}: tensor '{key}' has shape {tuple(value.shape)}, expected {tuple(ref.shape)}"
            )
        loaded[key] = value.to(ref.dtype)
    net.load_state_dict(loaded)
    return net.eval()


def load_network(ds: Dataset) -> nn.Module:
    """Rebuild the network of a committed estimator or policy version."""
    if ds.kind not in MODEL_KINDS:
        raise NinjaError(f"{ds.ref} is a '{ds.kind}' dataset, not a model ({', '.join(MODEL_KINDS)})")
    attrs = ds.attrs
    if attrs["architecture"].get("name") == RL_ARCHITECTURE:
        raise NinjaError(
            f"{ds.ref} is the RL baseline's SAC policy; it runs only as the rl method of `roboninja evaluate`"
        )
    return _load_state(build(attrs["architecture"]), read_weights(ds), ds.ref)


def read_weights(ds: Dataset) -> dict[str, np.ndarray]:
    """Every weight tensor of a model version, each checked against its committed hash.

    A network with one flipped byte still runs and gives wrong answers, so no model is used
    unchecked; hashing what was read anyway costs ~1 ms per MB (docs/benchmarks.md)."""
    manifest = ds.attrs["manifest"]
    state = {}
    for name in ds.attrs["tensors"]:
        path = f"weights/{name}"
        see = f"see `roboninja data verify {ds.ref}`"
        try:
            array = ds.group[path]
        except KeyError:
            raise SchemaError(f"{ds.ref}: missing array '{path}'") from None
        try:
            values = array[...]
        except Exception as e:  # zarr/numcodecs raise many types for undecodable chunks
            raise CorruptDataError(
                f"{ds.ref}: array '{path}' cannot be decoded ({type(e).__name__}); {see}"
            ) from e
        want = manifest.get(path, {}).get("sha256")
        if values_digest(values, array.dtype, tuple(array.shape)) != want:
            raise CorruptDataError(f"{ds.ref}: array '{path}' does not match its committed hash; {see}")
        state[name] = values
    return state


def network_payload(ds: Dataset) -> dict[str, Any]:
    """A model version as plain data (architecture, arrays, image), for workers without the store."""
    attrs = ds.attrs
    state = read_weights(ds)
    return {
        "ref": ds.ref,
        "hash": ds.content_hash,
        "architecture": attrs["architecture"],
        "state": state,
        "image": attrs["image"],
    }


def network_from_payload(payload: dict[str, Any]) -> nn.Module:
    return _load_state(build(payload["architecture"]), payload["state"], payload["ref"])


def image_of(ds_attrs: dict[str, Any]) -> ImageConfig:
    return ImageConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in ds_attrs["image"].items()})


def check_same_resolution(a: ImageConfig, b: ImageConfig, a_name: str, b_name: str) -> None:
    """An estimator's masks feed the policy's distance image: both must use one image window."""
    if a != b:
        raise NinjaError(
            f"{a_name} works on {a.resolution} px images of x∈{list(a.x_range)}, y∈{list(a.y_range)}, "
            f"but {b_name} on {b.resolution} px of x∈{list(b.x_range)}, y∈{list(b.y_range)}; "
            "use models trained on cores of one resolution"
        )


def export(ds: Dataset, folder: Path) -> list[Path]:
    """Write `model.safetensors` + `config.json` for a model version; returns the two paths."""
    from safetensors.torch import save_file

    net = load_network(ds)
    attrs = ds.attrs
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise NinjaError(f"cannot create {folder}: {e.strerror}") from None
    weights = folder / WEIGHTS_FILE
    save_file({k: v.contiguous() for k, v in net.state_dict().items()}, str(weights))
    keep = ("architecture", "image", "scene", "training", "kind", "metrics", "validation", "extra_cores")
    config = {
        "type": ds.kind,
        "roboninja_version": __version__,
        "source": {"ref": ds.ref, "content_hash": ds.content_hash},
        **{k: attrs[k] for k in keep if k in attrs},
    }
    path = folder / CONFIG_FILE
    path.write_text(json.dumps(config, indent=2))
    return [weights, path]


def read_export(folder: Path) -> tuple[dict[str, Any], nn.Module]:
    """(config, network) from an exported folder; one-line errors for anything missing or foreign."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    config_path, weights = folder / CONFIG_FILE, folder / WEIGHTS_FILE
    for path in (config_path, weights):
        if not path.is_file():
            raise InputFileError(f"{folder}: no {path.name} (export one with `roboninja data export`)")
    try:
        config = json.loads(config_path.read_text())
    except (OSError, ValueError) as e:
        raise InputFileError(f"{config_path}: not readable JSON ({e})") from None
    if config.get("type") not in MODEL_KINDS or "architecture" not in config:
        raise InputFileError(f"{config_path}: not a roboninja estimator or policy config")
    try:
        state = {k: v.numpy() for k, v in load_file(str(weights)).items()}
    except (SafetensorError, OSError) as e:
        raise InputFileError(f"{weights}: not a readable safetensors file ({e})") from None
    net = _load_state(build(config["architecture"]), state, str(weights))
    return config, net
