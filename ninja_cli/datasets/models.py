"""Models are datasets: weights as named arrays, the architecture in attributes, no pickles.

A committed `estimator` or `policy` version holds one array per state_dict tensor under
`weights/` and the network's config in `attrs["architecture"]`; loading rebuilds the network
from that config and copies the arrays in, so nothing is ever unpickled. For sharing, a version
goes out as a Hugging Face model folder (`nets.hub`: `model.safetensors`, `config.json`, a
`README.md` model card), which `UNet.from_pretrained`, `PolicyNet.from_pretrained` and, for the
RL baseline, `rl.networks.load_sac` read without the store. Its config.json carries the
version's lineage (refs and content hashes), so an import records where it came from.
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
from ninja_cli.learning.nets.hub import (
    CARD_FILE,
    CONFIG_FILE,
    PAPER_URL,
    WEIGHTS_FILE,
    check_config,
    read_config,
    write_file,
    write_json,
    write_safetensors,
)
from ninja_cli.learning.nets.policy import PolicyNet, PolicyNetConfig
from ninja_cli.learning.nets.unet import UNet, UNetConfig
from ninja_cli.store.attrs import flatten
from ninja_cli.store.commit import DatasetWriter
from ninja_cli.store.hashing import values_digest
from ninja_cli.store.store import Dataset, Store

ARCHITECTURES: dict[str, tuple[type, type]] = {
    "unet": (UNet, UNetConfig),
    "policy_cnn": (PolicyNet, PolicyNetConfig),
}
RL_ARCHITECTURE = "sb3_sac"  # built by rl.networks, imported only where needed: SB3 is heavy
MODEL_KINDS = ("estimator", "policy")
PRIOR_FILE = "prior.safetensors"  # an estimator's mean train mask, for `data show --plot` after import
EXPORTED_ATTRS = ("image", "scene", "training", "kind", "metrics", "validation", "extra_cores", "precision")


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


def write_weights(w: DatasetWriter, net: nn.Module, architecture: dict[str, Any] | None = None) -> None:
    """One array per state_dict tensor, and the architecture and tensor names in attributes
    (`architecture` for networks built outside `ARCHITECTURES`, the RL baseline's)."""
    state = net.state_dict()
    for name, tensor in state.items():
        w.array(f"weights/{name}", tensor.detach().cpu().numpy(), compress=False)
    w.attrs.update(architecture=architecture or architecture_of(net), tensors=list(state))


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
            f"{ds.ref} is the RL baseline's SAC policy; it runs as the rl method of `roboninja evaluate`, "
            "or exported (`roboninja data export`) in stable-baselines3"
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


def _fresh(architecture: dict[str, Any]) -> nn.Module:
    """An untrained network of any stored architecture, the RL baseline's SAC policy included."""
    if architecture.get("name") == RL_ARCHITECTURE:
        from ninja_cli.learning.rl.networks import build_policy, config_from

        try:
            return build_policy(config_from(architecture))
        except (KeyError, TypeError, ValueError) as e:
            raise SchemaError(f"architecture {RL_ARCHITECTURE!r} has a bad config: {e}") from None
    return build(architecture)


def _hub_config(net: nn.Module, architecture: dict[str, Any]) -> dict[str, Any]:
    if architecture["name"] == RL_ARCHITECTURE:
        from ninja_cli.learning.rl.networks import config_from, hub_config

        return hub_config(config_from(architecture))
    return net.hub_config()


def export(ds: Dataset, folder: Path) -> list[Path]:
    """Write a model version as a Hugging Face model folder; returns the files written.

    Besides the weights, the features and the input constants (`nets.hub`), config.json keeps the
    version's training record, loss history and lineage (`source`: its ref, content hash and
    parents' tree), and README.md says the same to a reader."""
    from ninja_cli.store.inspect import lineage

    if ds.kind not in MODEL_KINDS:
        raise NinjaError(f"{ds.ref} is a '{ds.kind}' dataset, not a model ({', '.join(MODEL_KINDS)})")
    attrs = ds.attrs
    net = _load_state(_fresh(attrs["architecture"]), read_weights(ds), ds.ref)
    tree = lineage(Store(ds.path.parent.parent), ds)
    config = {
        **_hub_config(net, attrs["architecture"]),
        "roboninja_version": __version__,
        "source": {
            "ref": ds.ref,
            "content_hash": ds.content_hash,
            "stage": attrs["stage"],
            "parents": tree["parents"],
        },
        **{k: attrs[k] for k in EXPORTED_ATTRS if k in attrs},
        "history": {
            name: ds.group[f"history/{name}"][...].tolist()
            for name in ("train_loss", "val_loss")
            if f"history/{name}" in ds.group
        },
    }
    if attrs["architecture"]["name"] == RL_ARCHITECTURE:
        config["sac"] = attrs["params"].get("sac", {})
    try:
        folder.mkdir(parents=True, exist_ok=True)
        written = [folder / WEIGHTS_FILE, folder / CONFIG_FILE, folder / CARD_FILE]
        write_safetensors(net.state_dict(), written[0])
        write_json(config, written[1])
        write_file(written[2], model_card(config))
        if "prior/p_core" in ds.group and ds.group["prior/p_core"].size:
            written.append(folder / PRIOR_FILE)
            write_safetensors({"p_core": torch.as_tensor(ds.group["prior/p_core"][...])}, written[-1])
    except OSError as e:
        raise NinjaError(f"cannot write the export to {folder}: {e.strerror}") from None
    return written


def _lineage_lines(node: dict[str, Any], depth: int = 0) -> list[str]:
    lines = []
    for parent in node.get("parents", []):
        note = f" ({parent['error']})" if parent.get("error") else ""
        lines.append(
            f"{'  ' * depth}- `{parent['ref']}` ({parent.get('stage', '?')}), content hash `{parent['hash']}`{note}"
        )
        lines += _lineage_lines(parent, depth + 1)
    return lines


LOAD_SNIPPETS = {
    "unet": """from ninja_cli.learning.nets.unet import UNet

net = UNet.from_pretrained("{folder}")  # checks config.json's input constants
p_core = torch.sigmoid(net(collision_map))  # (B, 1, R, R) → P(core); core where ≥ 1 − core_threshold""",
    "policy_cnn": """from ninja_cli.learning.nets.policy import PolicyNet

net = PolicyNet.from_pretrained("{folder}")  # checks config.json's input constants
theta_k, theta_v = net(images).unbind(1)  # (B, 3, R, R) [distance, knife, tolerance] → radians""",
    RL_ARCHITECTURE: """from ninja_cli.learning.rl.networks import load_sac

model = load_sac("{folder}")  # a fresh stable-baselines3 SAC; load_sac(folder, env) to train on
action, _ = model.predict(observation, deterministic=True)  # (3, r, r) → [-1, 1]²; × action_scale = rad""",
}


def model_card(config: dict[str, Any]) -> str:
    """The README.md of an export: what it is, what it was trained on, how well it did, how to load it."""
    source, name = config["source"], config["architecture"]
    what = {"unet": "RoboNinja state estimator (U-Net): collision map → P(core)"}.get(
        name, f"RoboNinja cutting policy ({config.get('kind', '?')}): images → (θ_k, θ_v)"
    )
    scores = {k: config[k] for k in ("metrics", "validation") if k in config}
    folder = "path/to/this/folder"  # or, after `push_to_hub`, the repository's id
    return "\n".join(
        [
            "---",
            "library_name: roboninja",
            "license: mit",
            "tags:",
            *(f"- {t}" for t in ("robotics", "roboninja", "model_hub_mixin", "pytorch_model_hub_mixin")),
            "---",
            "",
            f"# {source['ref']}: {what}",
            "",
            f"Exported by roboninja {config['roboninja_version']} from `{source['ref']}` "
            f"(stage {source['stage']}, content hash `{source['content_hash']}`), a rebuild of "
            f"[RoboNinja (RSS 2023)]({PAPER_URL}). Architecture `{name}`, "
            f"trained on {config['image']['resolution']} px images.",
            "",
            "## Training data (lineage)",
            "",
            *(_lineage_lines(source) or ["- none recorded"]),
            "",
            "## Inputs",
            "",
            "Made with these constants; loading checks them (`input_constants` in config.json):",
            "",
            "```json",
            json.dumps(config["input_constants"], indent=2),
            "```",
            "",
            "## Metrics",
            "",
            "| metric | value |",
            "|---|---|",
            *(
                f"| {k} | {v:.4g} |" if isinstance(v, float) else f"| {k} | {v} |"
                for k, v in flatten(scores).items()
            ),
            "",
            "## How to load",
            "",
            "With roboninja installed (`pip install .` in its repository; torch, safetensors, huggingface_hub "
            "and stable-baselines3 come with it):",
            "",
            "```python",
            LOAD_SNIPPETS[name].format(folder=folder),
            "```",
            "",
            "`roboninja data import FOLDER` commits it to a roboninja store again, with this lineage.",
            "",
        ]
    )


def export_architecture(config: dict[str, Any]) -> dict[str, Any] | None:
    """The stored `architecture` attribute of an export's config, either layout; None if neither."""
    architecture = config.get("architecture")
    # exports before roboninja_kind: {"type": kind, "architecture": {"name": …, "config": …}}
    if isinstance(architecture, dict):
        return architecture
    if isinstance(architecture, str) and isinstance(config.get("config"), dict):
        return {"name": architecture, "config": config["config"]}
    return None


def export_kind(config: dict[str, Any]) -> str | None:
    return config.get("roboninja_kind", config.get("type"))


def read_export(folder: Path) -> tuple[dict[str, Any], nn.Module]:
    """(config, network) from an exported folder; one-line errors for anything missing or foreign.

    Both layouts load: `roboninja_kind` with checked input constants, and the older `type`."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    config = read_config(folder)
    config_path, weights = folder / CONFIG_FILE, folder / WEIGHTS_FILE
    if not weights.is_file():
        raise InputFileError(f"{folder}: no {WEIGHTS_FILE} (export one with `roboninja data export`)")
    architecture = export_architecture(config)
    if export_kind(config) not in MODEL_KINDS or architecture is None:
        raise InputFileError(f"{config_path}: not a roboninja estimator or policy config")
    if "roboninja_kind" in config:
        check_config(config, config["roboninja_kind"], architecture["name"], str(config_path))
    try:
        state = {k: v.numpy() for k, v in load_file(str(weights)).items()}
    except (SafetensorError, OSError) as e:
        raise InputFileError(f"{weights}: not a readable safetensors file ({e})") from None
    return config, _load_state(_fresh(architecture), state, str(weights))


def read_prior(folder: Path) -> np.ndarray:
    """An exported estimator's mean train mask, or an empty one where the export has none."""
    from safetensors.numpy import load_file

    path = folder / PRIOR_FILE
    if not path.is_file():
        return np.zeros((0, 0), np.float32)
    try:
        return load_file(str(path))["p_core"].astype(np.float32)
    except Exception as e:  # safetensors raises its own error or KeyError for a foreign file
        raise InputFileError(f"{path}: not a roboninja prior ({type(e).__name__})") from None
