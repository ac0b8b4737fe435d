"""Corrupt data never runs silently (issue #18 §1): a model whose bytes differ from the committed
hashes, a stage input with an undecodable chunk and a half-written training checkpoint each end in
one line that names what is broken and what to run, with exit code 2 and no traceback."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
import torch
from torch import nn

from ninja_cli.errors import CorruptDataError, InputFileError
from ninja_cli.learning.nets.training import TrainConfig, fit
from ninja_cli.store import Store
from ninja_cli.store.runs import RUNS_DIR
from tests.test_cli import one_line_error


@pytest.fixture()
def store(trained: tuple[Store, dict], tmp_path: Path) -> Store:
    """A writable copy of the tiny trained store."""
    root = tmp_path / "data"
    shutil.copytree(trained[0].root, root, ignore=shutil.ignore_patterns(RUNS_DIR))
    return Store(root)


def _first_chunk(store: Store, ref: str, prefix: str) -> tuple[str, Path]:
    """(array path, its first chunk file) of the largest array under `prefix` in version `ref`."""
    ds = store.open(ref)
    arrays = [
        (p, a) for p, a in ds.group.members(max_depth=None) if p.startswith(prefix) and hasattr(a, "shape")
    ]
    path, _ = max(arrays, key=lambda item: item[1].size)
    folder = ds.path / path
    chunk = sorted(f for f in folder.iterdir() if not f.name.startswith("."))[0]
    chunk.chmod(0o644)
    return path, chunk


def _flip(chunk: Path) -> None:
    data = bytearray(chunk.read_bytes())
    data[len(data) // 2] ^= 0x01
    chunk.write_bytes(bytes(data))


def _evaluate(cli, store: Store, method: str = "roboninja"):
    return cli(
        "evaluate", "--preset", "tiny", "--env", "geometric", "--methods", method,
        "--limit", "1", "--data-dir", store.root,
    )  # fmt: skip


def test_a_flipped_byte_in_the_estimator_stops_evaluate(cli, store: Store) -> None:
    path, chunk = _first_chunk(store, "estimator@latest", "weights/")
    _flip(chunk)
    ref = store.open("estimator@latest").ref
    one_line_error(_evaluate(cli, store), ref, path, "roboninja data verify")
    assert not store.versions("evaluation")


def test_a_flipped_byte_in_a_policy_stops_evaluate_and_export(cli, store: Store, tmp_path: Path) -> None:
    ds = store.newest("policy", kind="adaptive")
    path, chunk = _first_chunk(store, ds.ref, "weights/")
    _flip(chunk)
    one_line_error(_evaluate(cli, store), ds.ref, path)
    out = tmp_path / "export"
    one_line_error(cli("data", "export", ds.ref, out, "--data-dir", store.root), ds.ref, path)
    assert not (out / "model.safetensors").exists()


def test_a_truncated_weight_chunk_is_one_line_not_a_reshape_traceback(cli, store: Store) -> None:
    path, chunk = _first_chunk(store, "estimator@latest", "weights/")
    chunk.write_bytes(chunk.read_bytes()[: chunk.stat().st_size // 2])
    one_line_error(_evaluate(cli, store), path, "cannot be decoded")


def test_a_corrupt_cores_chunk_stops_the_stages_that_read_it(cli, store: Store) -> None:
    ref = store.open("cores@latest").ref
    path, chunk = _first_chunk(store, ref, "")
    _flip(chunk)
    one_line_error(_evaluate(cli, store, "greedy"), f"{ref} is corrupt", path, "roboninja data verify")
    with pytest.raises(CorruptDataError):
        store.open(ref, verify=True)


def test_a_truncated_checkpoint_names_the_file_and_no_resume(tmp_path: Path) -> None:
    net = nn.Sequential(nn.Linear(2, 2))
    checkpoint = tmp_path / "checkpoint.pt"
    torch.save({"model": net.state_dict(), "optim": {}, "epoch": 1, "history": {}}, checkpoint)
    checkpoint.write_bytes(checkpoint.read_bytes()[:100])
    config = TrainConfig(epochs=1, steps_per_epoch=1, batch_size=2, precision="fp32", channels_last=False)

    def batch(generator: torch.Generator, n: int) -> tuple[torch.Tensor, torch.Tensor]:
        return torch.zeros(n, 2), torch.zeros(n, 2)

    with pytest.raises(InputFileError, match=r"checkpoint\.pt.*--no-resume"):
        fit(net, config, batch, nn.functional.mse_loss, device=torch.device("cpu"), checkpoint=checkpoint)
