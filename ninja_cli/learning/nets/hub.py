"""The networks as Hugging Face model folders: `UNet.from_pretrained(dir)` needs no roboninja store.

A folder holds `model.safetensors` (the state_dict, names unchanged), `config.json` and, when
`roboninja data export` wrote it, a `README.md` model card. `config.json` names the model with
`roboninja_kind` (never `type`, LeRobot's registry key, which makes LeRobot's loader look for a
policy class of that name), the network's dataclass config under `config` (which
`PyTorchModelHubMixin` decodes into the constructor's argument), the input and output features,
and the constants the inputs are made with (`input_constants`). A network fed images made with
other constants runs and answers wrongly, so every load checks them and stops with one line.
"""

from __future__ import annotations

import json
import math
import os
import typing
from dataclasses import asdict
from pathlib import Path
from typing import Any, ClassVar

import torch
from huggingface_hub import PyTorchModelHubMixin, hf_hub_download

from ninja_cli import images
from ninja_cli.errors import InputFileError
from ninja_cli.kinematics import BLADE_HEIGHT
from ninja_cli.store.attrs import flatten

CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"
CARD_FILE = "README.md"
PAPER_URL = "https://arxiv.org/abs/2302.11553"


def input_constants() -> dict[str, Any]:
    """What this code's input images and masks mean, as numbers (see `ninja_cli.images`)."""
    return {
        "distance_clip": images.DISTANCE_CLIP,
        "tolerance_range": images.TOLERANCE_RANGE,
        "knife_image": {
            "blade_height": BLADE_HEIGHT,
            "fade_px": images.KNIFE_FADE_PX,
            "tip": 1.0,
            "spine": images.KNIFE_SPINE,
        },
        "core_threshold": images.CORE_THRESHOLD,
    }


def check_config(config: dict[str, Any], kind: str, architecture: str, where: str) -> None:
    """A clear error unless `config` is a `kind` model of `architecture` made with this code's
    input constants."""
    if config.get("roboninja_kind", config.get("type")) != kind or config.get("architecture") != architecture:
        found = f"{config.get('roboninja_kind', config.get('type'))!r}/{config.get('architecture')!r}"
        raise InputFileError(f"{where}: not a roboninja {kind} of architecture {architecture!r} ({found})")
    if "input_constants" not in config:
        raise InputFileError(
            f"{where}: no input_constants (an export of an older roboninja); "
            "import it with `roboninja data import` and export it again"
        )
    have, want = flatten(config["input_constants"]), flatten(input_constants())
    for key, value in want.items():
        got = have.get(key)
        if not isinstance(got, (int, float)) or not math.isclose(got, value, rel_tol=1e-9):
            raise InputFileError(
                f"{where}: made for input constant {key} = {got}, this roboninja uses {value}; "
                "its inputs would not be the images it was trained on"
            )


def read_config(folder: Path) -> dict[str, Any]:
    """`config.json` of a model folder, or one line saying why it cannot be read."""
    path = folder / CONFIG_FILE
    if not path.is_file():
        raise InputFileError(f"{folder}: no {CONFIG_FILE} (export one with `roboninja data export`)")
    try:
        config = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as e:
        raise InputFileError(f"{path}: not readable JSON ({e})") from None
    if not isinstance(config, dict):
        raise InputFileError(f"{path}: not a roboninja model config")
    return config


def write_file(path: Path, data: bytes | str) -> None:
    """Write through a temporary file renamed over `path`: the new file gets 0o666 less the umask,
    as `open` makes it, and neither a half-written file nor an old file's mode survives."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        tmp.write_bytes(data.encode() if isinstance(data, str) else data)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_safetensors(state: dict[str, torch.Tensor], path: Path) -> None:
    """`state` as safetensors, readable by whoever may read config.json (safetensors' own
    `save_file` makes 0600 files that the other users of a shared folder cannot read)."""
    from safetensors.torch import save

    write_file(
        path, save({k: v.detach().cpu().contiguous() for k, v in state.items()}, metadata={"format": "pt"})
    )


def write_json(data: dict[str, Any], path: Path) -> None:
    write_file(path, json.dumps(data, indent=2, ensure_ascii=False) + "\n")


def features(architecture: str, config: Any) -> dict[str, Any]:
    """The input and output features of a network, in the spirit of LeRobot's config.json."""
    r = config.resolution
    if architecture == "unet":
        return {
            "input_features": {
                "collision_map": {
                    "shape": [1, r, r],
                    "dtype": "float32",
                    "meaning": "1 at each contact pixel",
                }
            },
            "output_features": {
                "core_logits": {
                    "shape": [1, r, r],
                    "dtype": "float32",
                    "meaning": "logits of P(core); a pixel is core where P(core) ≥ 1 − core_threshold",
                }
            },
        }
    inputs: dict[str, Any] = {
        "image": {
            "shape": [config.in_channels, r, r],
            "dtype": "float32",
            "channels": [
                "signed distance to the core mask in image widths, clipped to ±distance_clip",
                "knife image (knife_image)",
                "tolerance τ / tolerance_range, constant",
            ],
        }
    }
    if config.state_inputs:
        inputs["state"] = {
            "shape": [config.state_inputs],
            "dtype": "float32",
            "names": ["x", "y", "theta", "tolerance"],
        }
    return {
        "input_features": inputs,
        "output_features": {
            "action": {"shape": [2], "dtype": "float32", "names": ["theta_k", "theta_v"], "unit": "rad"}
        },
    }


class HubMixin(
    PyTorchModelHubMixin,
    library_name="roboninja",
    license="mit",
    tags=["robotics", "roboninja"],
    paper_url=PAPER_URL,
):
    """`PyTorchModelHubMixin` with roboninja's config.json: kind, architecture and input constants
    are written by `save_pretrained` and checked by `from_pretrained`; weights load strictly."""

    roboninja_kind: ClassVar[str]
    architecture_name: ClassVar[str]

    def hub_config(self) -> dict[str, Any]:
        """The config.json of this network, without the store's lineage (`models.export` adds it)."""
        return {
            "roboninja_kind": self.roboninja_kind,
            "architecture": self.architecture_name,
            "config": asdict(self.config),
            "input_constants": input_constants(),
            **features(self.architecture_name, self.config),
        }

    def _save_pretrained(self, save_directory: Path) -> None:
        write_safetensors(self.state_dict(), save_directory / WEIGHTS_FILE)
        write_json(self.hub_config(), save_directory / CONFIG_FILE)

    @classmethod
    def _from_pretrained(
        cls,
        *,
        model_id: str,
        revision: str | None,
        cache_dir: str | Path | None,
        force_download: bool,
        local_files_only: bool,
        token: str | bool | None,
        map_location: str = "cpu",
        strict: bool = True,
        **model_kwargs: Any,
    ):
        if os.path.isdir(model_id):
            config = read_config(Path(model_id))
        else:
            config = read_config(
                Path(
                    hf_hub_download(
                        repo_id=model_id,
                        filename=CONFIG_FILE,
                        revision=revision,
                        cache_dir=cache_dir,
                        force_download=force_download,
                        token=token,
                        local_files_only=local_files_only,
                    )
                ).parent
            )
        where = f"{model_id}/{CONFIG_FILE}"
        check_config(config, cls.roboninja_kind, cls.architecture_name, where)
        if isinstance(model_kwargs.get("config"), dict):  # the mixin decodes only unpostponed annotations
            config_class = typing.get_type_hints(cls.__init__)["config"]
            try:
                model_kwargs["config"] = config_class(**model_kwargs["config"])
            except (TypeError, ValueError) as e:
                raise InputFileError(f"{where}: a bad {config_class.__name__} ({e})") from None
        return super()._from_pretrained(
            model_id=model_id,
            revision=revision,
            cache_dir=cache_dir,
            force_download=force_download,
            local_files_only=local_files_only,
            token=token,
            map_location=map_location,
            strict=strict,
            **model_kwargs,
        )
