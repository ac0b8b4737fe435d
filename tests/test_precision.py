"""Network precision: `auto` never picks emulated bf16, the choice is measured once per machine
and recorded, and a model trained in one format evaluates the same in the other."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from ninja_cli import images
from ninja_cli.config import Precision
from ninja_cli.datasets.coreset import CoreSet
from ninja_cli.datasets.models import load_network
from ninja_cli.learning import estimation, policy_learning
from ninja_cli.learning.nets import precision
from ninja_cli.learning.nets.training import TrainConfig, fit
from ninja_cli.learning.nets.unet import UNet, UNetConfig
from ninja_cli.store import Store
from stages import train_estimator


@pytest.fixture()
def machine(monkeypatch: pytest.MonkeyPatch, tmp_path: Path):
    """A fake CPU with the given flags, an empty cache directory, and a count of probe runs."""
    runs = []

    def make(flags: tuple[str, ...] | None, speedup: float = 3.0):
        info = precision.CpuInfo("Test CPU", "AVX512", flags)
        monkeypatch.setattr(precision, "cpu_info", lambda: info)
        monkeypatch.setattr(precision, "measure_bf16_speedup", lambda: runs.append(1) or speedup)
        monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
        precision.machine_precision.cache_clear()
        return runs

    yield make
    precision.machine_precision.cache_clear()


def test_no_bf16_units_means_float32_without_measuring(machine) -> None:
    runs = machine(("fpu", "sse2", "avx2", "fma"))
    assert precision.resolve("auto") is Precision.fp32
    assert precision.resolve("bf16") is Precision.bf16  # asked for explicitly, it is given
    assert runs == []


def test_bf16_units_are_measured_once_per_machine_and_cached(machine, tmp_path: Path) -> None:
    runs = machine(("avx2", "avx512f", "amx_bf16"), speedup=2.5)
    assert precision.resolve("auto") is Precision.bf16
    cached = json.loads((tmp_path / "cache" / "roboninja" / "precision.json").read_text())
    assert [entry["speedup"] for entry in cached.values()] == [2.5]
    precision.machine_precision.cache_clear()  # a new process: the file answers, no second probe
    assert precision.resolve("auto") is Precision.bf16
    assert runs == [1]


def test_bf16_units_that_do_not_pay_give_float32(machine) -> None:
    machine(("avx512_bf16",), speedup=1.05)
    assert precision.resolve(Precision.auto) is Precision.fp32


def test_unknown_flags_are_measured(machine) -> None:
    runs = machine(None, speedup=0.05)
    assert precision.resolve("auto") is Precision.fp32
    assert runs == [1]


def test_a_corrupt_cache_file_is_measured_again(machine, tmp_path: Path) -> None:
    runs = machine(("amx_bf16",), speedup=2.0)
    path = tmp_path / "cache" / "roboninja" / "precision.json"
    path.parent.mkdir(parents=True)
    path.write_text("{not json")
    assert precision.resolve("auto") is Precision.bf16
    assert runs == [1]


def test_the_cpu_is_described() -> None:
    info = precision.cpu_info()
    assert info.capability == torch.backends.cpu.get_cpu_capability()
    assert info.model in info.describe() and "bf16" in info.describe()


def test_train_config_rejects_an_unknown_precision() -> None:
    with pytest.raises(ValueError, match="precision"):
        TrainConfig(precision="fp16")


def trained_unet(cores: CoreSet, config: TrainConfig, extra_cores: int = 0) -> torch.nn.Module:
    """A U-Net trained on the train split of `cores` (+ fresh cores), seed 0."""
    pool = train_estimator.build_train_pool(cores, extra_cores)
    torch.manual_seed(0)
    net = UNet(UNetConfig(resolution=cores.image.resolution))
    make_batch = estimation.batch_maker(pool, cores.image)
    fit(net, config, make_batch, estimation.bce_loss, device=torch.device("cpu"))
    return net


@pytest.mark.parametrize("trained_in", ["fp32", "bf16"])
def test_an_estimator_evaluates_the_same_in_either_precision(tiny_store: Store, trained_in: str) -> None:
    cores = CoreSet(tiny_store.open("cores@latest"))
    net = trained_unet(
        cores, TrainConfig(epochs=2, steps_per_epoch=4, batch_size=8, lr=1e-3, precision=trained_in)
    )
    pool = train_estimator.build_train_pool(cores, 0)
    generator = torch.Generator().manual_seed(1)
    maps, _ = estimation.batch_maker(pool, cores.image)(generator, 16)
    p32 = estimation.Estimator(net, cores.image, precision="fp32").probability(maps[:, 0])
    p16 = estimation.Estimator(net, cores.image, precision="bf16").probability(maps[:, 0])
    assert float((p32 - p16).abs().max()) < 0.05
    agree = (images.core_from_probability(p32.numpy()) == images.core_from_probability(p16.numpy())).mean()
    assert agree > 0.99


def test_a_policy_evaluates_the_same_in_either_precision(trained: tuple[Store, dict]) -> None:
    store, _ = trained
    ds = store.open("policy@latest")
    assert ds.attrs["params"]["training"]["precision"] == "fp32"  # the fixture forces float32
    cores = CoreSet(store.open("cores@v1"))
    net = load_network(ds)
    distance, poses, tau = _observation_parts(cores, 8)  # batch ≥ 4: bf16 autocasts it
    a32 = policy_learning.CuttingPolicy(net, cores.image, cores.scene, precision="fp32").act(
        distance, poses, tau
    )
    a16 = policy_learning.CuttingPolicy(net, cores.image, cores.scene, precision="bf16").act(
        distance, poses, tau
    )
    assert float((a32 - a16).abs().max()) < 0.02  # radians; a knife step turns by ~0.1


def _observation_parts(cores: CoreSet, n: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    masks = np.stack([cores.mask(i % len(cores)) for i in range(n)]).astype(bool)
    distance = torch.as_tensor(np.stack([images.distance_image(m) for m in masks]))
    rng = np.random.default_rng(0)
    poses = torch.as_tensor(
        np.column_stack([rng.uniform(0.45, 0.5, n), rng.uniform(0.1, 0.2, n), rng.uniform(-0.3, 0.3, n)]),
        dtype=torch.float32,
    )
    return distance, poses, torch.full((n,), 0.005)


def test_training_records_its_precision_and_a_change_retrains(tiny_store: Store, cli, tmp_path: Path) -> None:
    store = Store(tmp_path / "data")
    cores = tiny_store.root / "cores"
    store.root.mkdir(parents=True)
    (store.root / "cores").symlink_to(cores, target_is_directory=True)
    common = ("train-estimator", "--preset", "tiny", "--data-dir", str(store.root))
    first = cli.json(*common, "--precision", "fp32")
    again = cli.json(*common, "--precision", "fp32")
    other = cli.json(*common, "--precision", "bf16")
    assert again["ref"] == first["ref"] and other["ref"] != first["ref"]
    for ref, fmt in ((first["ref"], "fp32"), (other["ref"], "bf16")):
        attrs = store.open(ref).attrs
        assert attrs["params"]["training"]["precision"] == fmt
        assert attrs["precision"]["used"] == fmt and attrs["precision"]["cpu"]["capability"]
    auto = cli.json(*common)  # auto resolves to one of the two: a version made already
    assert auto["ref"] in (first["ref"], other["ref"])


def test_an_unknown_precision_is_a_usage_error(cli, tmp_path: Path) -> None:
    for command in (["train-estimator"], ["evaluate"], ["deploy", "--robot", "sim"], ["train"]):
        result = cli(*command, "--precision", "fp16", "--data-dir", str(tmp_path))
        assert result.exit_code == 2 and "fp16" in result.output and "Traceback" not in result.output
