"""Exports are Hugging Face model folders (issue #19): `from_pretrained` and SB3 load them without
the store, their input constants are checked, the RL policy exports too, an import keeps the
export's lineage, and the weights are as readable as the config. Offline: nothing is downloaded."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from huggingface_hub import ModelCard
from safetensors import safe_open

from ninja_cli.datasets.models import load_network, network_payload
from ninja_cli.errors import InputFileError
from ninja_cli.evaluation.methods.rl import RLMethod
from ninja_cli.learning.nets.policy import PolicyNet, PolicyNetConfig
from ninja_cli.learning.nets.unet import UNet, UNetConfig
from ninja_cli.store import Store
from tests.test_cli import one_line_error

CONSTANTS = {
    "distance_clip": 0.5,
    "tolerance_range": 0.02,
    "knife_image": {"blade_height": 0.042, "fade_px": 1.5, "tip": 1.0, "spine": 0.5},
    "core_threshold": 0.3,
}


@pytest.fixture(autouse=True)
def offline(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")


def policy_of_kind(store: Store, kind: str) -> str:
    return next(
        f"policy@v{v}" for v in store.versions("policy") if store.open(f"policy@v{v}").attrs["kind"] == kind
    )


def export(cli, store: Store, ref: str, folder: Path) -> dict:
    """Export `ref` through the CLI, then move the folder away from the store."""
    cli.json("data", "export", ref, folder / "staging", "--data-dir", store.root)
    shutil.move(folder / "staging", folder / "model")
    return json.loads((folder / "model" / "config.json").read_text())


def test_exports_load_with_from_pretrained_outside_the_store(
    trained: tuple[Store, dict], cli, tmp_path: Path
) -> None:
    store, _ = trained
    cases = (
        ("estimator@v1", UNet, (torch.rand(3, 1, 32, 32),), "estimator", "unet"),
        (policy_of_kind(store, "adaptive"), PolicyNet, (torch.rand(3, 3, 32, 32),), "policy", "policy_cnn"),
    )
    for ref, cls, inputs, kind, architecture in cases:
        ds = store.open(ref)
        config = export(cli, store, ref, tmp_path / kind)
        folder = tmp_path / kind / "model"
        assert "type" not in config  # LeRobot's registry key: its loader would look for a class 'policy'
        assert (config["roboninja_kind"], config["architecture"]) == (kind, architecture)
        assert config["input_constants"] == CONSTANTS
        assert config["input_features"] and config["output_features"]
        net = cls.from_pretrained(folder)
        assert isinstance(net, cls) and not net.training
        assert config["config"] == {k: getattr(net.config, k) for k in config["config"]}
        with torch.no_grad():
            assert torch.equal(net(*inputs), load_network(ds)(*inputs))
        with safe_open(str(folder / "model.safetensors"), "pt") as f:  # plain safetensors, names unchanged
            assert sorted(f.keys()) == sorted(ds.attrs["tensors"])
        card = ModelCard.load(folder / "README.md")
        assert card.data.library_name == "roboninja"
        parent = ds.attrs["parents"][0]
        for needle in (ds.content_hash, parent["hash"], f"{cls.__name__}.from_pretrained", "core_threshold"):
            assert needle in card.text, needle
        assert "| metric | value |" in card.text


def test_save_pretrained_keeps_the_constructor_and_state_dict(tmp_path: Path) -> None:
    for net, x in (
        (UNet(UNetConfig(resolution=32)), torch.rand(2, 1, 32, 32)),
        (PolicyNet(PolicyNetConfig(resolution=32)), torch.rand(2, 3, 32, 32)),
    ):
        keys = list(net.state_dict())
        folder = tmp_path / type(net).__name__
        net.eval().save_pretrained(folder)
        again = type(net).from_pretrained(folder)
        assert list(again.state_dict()) == keys and again.config == net.config
        with torch.no_grad():
            assert torch.equal(net(x), again(x))


def test_loads_refuse_other_input_constants(trained: tuple[Store, dict], cli, tmp_path: Path) -> None:
    store, _ = trained
    config = export(cli, store, "estimator@v1", tmp_path)
    folder = tmp_path / "model"
    config["input_constants"]["distance_clip"] = 0.4
    (folder / "config.json").write_text(json.dumps(config))
    with pytest.raises(InputFileError, match=r"distance_clip = 0\.4, this roboninja uses 0\.5"):
        UNet.from_pretrained(folder)
    one_line_error(cli("data", "import", folder, "--data-dir", tmp_path / "other"), "distance_clip")
    del config["input_constants"]
    (folder / "config.json").write_text(json.dumps(config))
    with pytest.raises(InputFileError, match="no input_constants"):
        UNet.from_pretrained(folder)
    with pytest.raises(InputFileError, match="not a roboninja policy"):
        PolicyNet.from_pretrained(folder)


def test_exports_of_the_older_type_layout_still_import(
    trained: tuple[Store, dict], cli, tmp_path: Path
) -> None:
    store, _ = trained
    ref = policy_of_kind(store, "adaptive")
    config = export(cli, store, ref, tmp_path)
    folder = tmp_path / "model"
    old = {
        "type": "policy",
        "architecture": {"name": config["architecture"], "config": config["config"]},
        "source": {"ref": ref, "content_hash": config["source"]["content_hash"]},
        **{k: config[k] for k in ("image", "scene", "training", "kind", "validation")},
    }
    (folder / "config.json").write_text(json.dumps(old))
    imported = cli.json("data", "import", folder, "--data-dir", tmp_path / "other")
    x = torch.rand(2, 3, 32, 32)
    with torch.no_grad():
        assert torch.equal(
            load_network(Store(tmp_path / "other").open(imported["ref"]))(x), load_network(store.open(ref))(x)
        )


def test_the_rl_policy_exports_and_acts_in_a_fresh_sac(
    trained: tuple[Store, dict], cli, tmp_path: Path
) -> None:
    from stable_baselines3 import SAC

    from ninja_cli.datasets.models import image_of
    from ninja_cli.learning.rl.networks import ACTION_SCALE, load_sac

    store, _ = trained
    ref = policy_of_kind(store, "rl")
    ds = store.open(ref)
    config = export(cli, store, ref, tmp_path)
    folder = tmp_path / "model"
    assert (config["roboninja_kind"], config["architecture"]) == ("policy", "sb3_sac")
    assert config["input_constants"] == CONSTANTS and config["action_scale"] == ACTION_SCALE
    model = load_sac(folder)
    assert isinstance(model, SAC)
    stored = RLMethod.from_payload(network_payload(ds), image_of(ds.attrs), None).policy
    r = config["config"]["resolution"]
    obs = np.random.default_rng(0).random((4, 3, r, r), dtype=np.float32)
    with torch.no_grad():
        want = stored.actor(torch.as_tensor(obs), deterministic=True).numpy()
        assert np.array_equal(model.policy.actor(torch.as_tensor(obs), deterministic=True).numpy(), want)
    action, _ = model.predict(obs, deterministic=True)
    np.testing.assert_allclose(action, want, atol=1e-6)
    assert all(torch.equal(v, stored.state_dict()[k]) for k, v in model.policy.state_dict().items())
    assert model.buffer_size == 1 and load_sac(folder, buffer_size=10).buffer_size == 10
    assert "load_sac" in (folder / "README.md").read_text()

    imported = cli.json("data", "import", folder, "--data-dir", tmp_path / "other")
    again = Store(tmp_path / "other").open(imported["ref"])
    assert again.attrs["kind"] == "rl" and again.attrs["architecture"] == ds.attrs["architecture"]
    back = RLMethod.from_payload(network_payload(again), image_of(again.attrs), None).policy
    with torch.no_grad():
        assert np.array_equal(back.actor(torch.as_tensor(obs), deterministic=True).numpy(), want)


def test_import_keeps_the_exports_lineage_and_plots_without_its_cores(
    trained: tuple[Store, dict], cli, tmp_path: Path
) -> None:
    store, _ = trained
    for ref in ("estimator@v1", policy_of_kind(store, "adaptive")):
        ds = store.open(ref)
        kind = ds.kind
        export(cli, store, ref, tmp_path / kind)
        folder = tmp_path / kind / "model"
        elsewhere = Store(tmp_path / kind / "elsewhere")
        imported = elsewhere.open(cli.json("data", "import", folder, "--data-dir", elsewhere.root)["ref"])
        source = imported.attrs["exported_from"]
        assert (source["ref"], source["content_hash"]) == (ds.ref, ds.content_hash)
        assert [(p["ref"], p["hash"]) for p in source["parents"]] == [
            (f"{p['kind']}@v{p['version']}", p["hash"]) for p in ds.attrs["parents"]
        ]
        assert imported.attrs["parents"] == []  # none of them is in that store
        for array in ("history/train_loss", "history/val_loss", "prior/p_core"):
            if array in ds.group:
                np.testing.assert_array_equal(imported.group[array][...], ds.group[array][...])
        png = tmp_path / kind / "plot.png"
        shown = cli.json("data", "show", imported.ref, "--plot", png, "--data-dir", elsewhere.root)
        assert png.read_bytes()[:4] == b"\x89PNG"
        assert "cores it was made from are not in this store" in shown["plot_note"]
        assert ds.ref in cli("data", "show", imported.ref, "--data-dir", elsewhere.root).stdout

    # where the cores are, the plot is the full one and the estimator's parent is real again
    here = Store(tmp_path / "here")
    shutil.copytree(store.root / "cores", here.root / "cores")
    imported = here.open(
        cli.json("data", "import", tmp_path / "estimator" / "model", "--data-dir", here.root)["ref"]
    )
    assert imported.attrs["parents"] == store.open("estimator@v1").attrs["parents"]
    shown = cli.json("data", "show", imported.ref, "--plot", tmp_path / "full.png", "--data-dir", here.root)
    assert shown["plot_note"] is None and (tmp_path / "full.png").stat().st_size > 20_000


def test_model_safetensors_is_as_readable_as_config_json(
    trained: tuple[Store, dict], cli, tmp_path: Path
) -> None:
    store, _ = trained
    folder = tmp_path / "model"
    for umask, mode in ((0o022, 0o644), (0o077, 0o600), (0o002, 0o664)):
        previous = os.umask(umask)
        try:
            cli.json("data", "export", "estimator@v1", folder, "--data-dir", store.root)
        finally:
            os.umask(previous)
        modes = {p.name: p.stat().st_mode & 0o777 for p in folder.iterdir()}
        assert set(modes.values()) == {mode}, (oct(umask), modes)


def test_the_cli_does_not_import_huggingface_hub() -> None:
    """`sensor serve` runs on a Pi without it: the hub comes only with the networks."""
    code = "import sys, ninja_cli.cli; print('huggingface_hub' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"
