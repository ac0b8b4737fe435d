"""The learning half: training lowers the loss, models round-trip, training resumes, the
pipeline skips finished work, and bad inputs give one-line errors."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from datetime import datetime
from pathlib import Path

import numpy as np
import pytest
import torch

from ninja_cli import presets
from ninja_cli.config import ImageConfig, Preset, SceneConfig
from ninja_cli.datasets.coreset import CoreSet
from ninja_cli.datasets.models import load_network, read_export
from ninja_cli.errors import NinjaError
from ninja_cli.geometry.polygon import validate_core
from ninja_cli.geometry.shapes import BROAD_FAMILY, OOD_CATEGORIES
from ninja_cli.learning import estimation, policy_learning
from ninja_cli.learning.nets.policy import PolicyNet, PolicyNetConfig
from ninja_cli.learning.nets.training import TrainConfig, fit
from ninja_cli.learning.nets.unet import UNet, UNetConfig
from ninja_cli.learning.settings import EstimatorSettings
from ninja_cli.store import Store
from ninja_cli.store.runs import RUNS_DIR
from stages import gen_cores, train, train_estimator
from tests.test_cli import one_line_error

CPU = torch.device("cpu")


def test_training_steps_lower_the_estimator_loss(tiny_store: Store) -> None:
    cores = CoreSet(tiny_store.open("cores@latest"))
    pool = train_estimator.build_train_pool(cores, 0)
    make_batch = estimation.batch_maker(pool, cores.image)
    torch.manual_seed(0)
    history = fit(
        UNet(UNetConfig(resolution=cores.image.resolution)),
        TrainConfig(epochs=4, steps_per_epoch=6, batch_size=8, lr=1e-3),
        make_batch,
        estimation.bce_loss,
        device=CPU,
    )
    assert history.train_loss[-1] < 0.8 * history.train_loss[0]


def test_training_steps_lower_the_policy_loss(trained: tuple[Store, dict]) -> None:
    store, _ = trained
    data_ds = store.open("policy-data@v1")
    cores = CoreSet(store.open("cores@v1"))
    data = policy_learning.PolicyData.load(data_ds.group, cores)
    rows, _ = data.split(0.0)
    torch.manual_seed(0)
    history = fit(
        PolicyNet(PolicyNetConfig(resolution=cores.image.resolution)),
        TrainConfig(epochs=4, steps_per_epoch=8, batch_size=16, lr=1e-3),
        policy_learning.batch_maker(data, rows, cores.image, cores.scene),
        policy_learning.mse_loss,
        device=CPU,
    )
    assert history.train_loss[-1] < 0.7 * history.train_loss[0]


def test_train_commits_every_model_and_a_second_call_does_no_work(trained: tuple[Store, dict], cli) -> None:
    store, first = trained
    stages = {row["stage"]: row for row in first["stages"]}
    assert set(stages) == {
        "optimize-demos",
        "augment-tolerance adaptive",
        "augment-tolerance non_adaptive",
        "train-estimator",
        "train-policy adaptive",
        "train-policy non_adaptive",
        "train-policy rl",
    }
    assert not any(row["reused"] for row in first["stages"])
    kinds = {
        store.open(stages[f"train-policy {k}"]["ref"]).attrs["kind"]
        for k in ("adaptive", "non_adaptive", "rl")
    }
    assert kinds == {"adaptive", "non_adaptive", "rl"}
    assert store.open("policy@latest").attrs["kind"] == "adaptive"  # trained last
    before = {k: store.versions(k) for k in ("demos", "policy-data", "estimator", "policy")}
    t0 = time.monotonic()
    second = cli.json("train", "--preset", "tiny", "--data-dir", store.root)
    assert time.monotonic() - t0 < 20
    assert all(row["reused"] for row in second["stages"])
    assert [r["ref"] for r in second["stages"]] == [r["ref"] for r in first["stages"]]
    assert {k: store.versions(k) for k in before} == before


def test_train_with_two_workers_runs_the_estimator_chain_beside_the_demos(
    trained: tuple[Store, dict], tmp_path: Path
) -> None:
    """--workers 2: the estimator → RL chain runs in its own process while the demos optimize.
    The demos, RL and adaptive results are those of the one-after-another run (RL is on one
    thread both ways), and the adaptive policy is still `policy@latest`."""
    source, first = trained
    root = tmp_path / "data"
    subprocess.run(["cp", "-r", str(source.root), str(root)], check=True)
    for kind in ("demos", "policy-data", "policy"):
        shutil.rmtree(root / kind)
    result = subprocess.run(
        _roboninja(
            "train",
            "--preset",
            "tiny",
            "--precision",
            "fp32",
            "--workers",
            "2",
            "--evaluate-ahead",
            "geometric",
            "--evaluate-collision",
            "tip",
            "--json",
            "--data-dir",
            str(root),
        ),
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    summary = json.loads(result.stdout)
    rows = {row["stage"]: row for row in summary["stages"]}
    before = {row["stage"]: row for row in first["stages"]}
    store = Store(root)
    assert rows["train-estimator"]["reused"]
    for stage in ("optimize-demos", "train-policy non_adaptive", "train-policy rl", "train-policy adaptive"):
        assert not rows[stage]["reused"]
        a, b = store.open(rows[stage]["ref"]), source.open(before[stage]["ref"])
        assert a.attrs["params"] == b.attrs["params"], stage
        if stage == "optimize-demos":
            assert a.content_hash == b.content_hash
        elif stage != "train-policy non_adaptive":  # trained on the fixture's thread count there
            for name in a.attrs["tensors"]:
                assert np.array_equal(a.group[f"weights/{name}"][...], b.group[f"weights/{name}"][...]), (
                    stage,
                    name,
                )
    assert store.open("policy@latest").attrs["kind"] == "adaptive"
    # what ran ahead while a process waited (if one did) is what this evaluate resumes
    assert summary["notes"] == []
    evaluated = subprocess.run(
        _roboninja(
            "evaluate",
            *("--preset", "tiny", "--env", "geometric", "--collision", "tip", "--workers", "2"),
            *("--precision", "fp32", "--json", "--data-dir", str(root)),
        ),
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert evaluated.returncode == 0, evaluated.stderr[-3000:]
    assert json.loads(evaluated.stdout)["resumed"] == summary["ahead_episodes"]
    # side by side: RL started (its commit time less its run time) before the demos were
    # committed; one after the other it starts after (commit times are whole seconds)
    rl = store.open(rows["train-policy rl"]["ref"])
    rl_start = datetime.fromisoformat(rl.attrs["created"]).timestamp() - rows["train-policy rl"]["seconds"]
    demos_end = datetime.fromisoformat(store.open(rows["optimize-demos"]["ref"]).attrs["created"]).timestamp()
    assert rl_start < demos_end - 1.5


def test_models_load_and_export_to_identical_outputs(
    trained: tuple[Store, dict], cli, tmp_path: Path
) -> None:
    store, _ = trained
    x = torch.rand(3, 1, 32, 32)
    for ref, inputs in (("estimator@v1", (x,)), ("policy@v1", (torch.rand(3, 3, 32, 32), torch.rand(3, 4)))):
        ds = store.open(ref)
        net = load_network(ds)
        again = load_network(store.open(ref))
        with torch.no_grad():
            out = net(*inputs)
            assert torch.equal(out, again(*inputs))
        folder = tmp_path / ref.replace("@", "_")
        cli.json("data", "export", ref, folder, "--data-dir", store.root)
        assert {"model.safetensors", "config.json", "README.md"} <= {p.name for p in folder.iterdir()}
        config, exported = read_export(folder)
        assert config["roboninja_kind"] == ds.kind and config["source"]["content_hash"] == ds.content_hash
        with torch.no_grad():
            assert torch.equal(out, exported.eval()(*inputs))
        other = tmp_path / "imported"
        imported = cli.json("data", "import", folder, "--data-dir", other)
        with torch.no_grad():
            assert torch.equal(out, load_network(Store(other).open(imported["ref"]))(*inputs))


def test_plots_draw_estimator_and_policy(trained: tuple[Store, dict], cli, tmp_path: Path) -> None:
    store, _ = trained
    for ref in ("estimator@v1", "policy@v1"):
        png = tmp_path / f"{ref.split('@')[0]}.png"
        cli.json("data", "show", ref, "--plot", png, "--data-dir", store.root)
        assert png.read_bytes()[:4] == b"\x89PNG" and png.stat().st_size > 20_000


def test_the_core_weight_scales_the_loss_of_core_pixels_only() -> None:
    logits = torch.linspace(-3, 3, 50).reshape(1, 1, 5, 10)
    core, free = torch.ones_like(logits), torch.zeros_like(logits)
    assert torch.allclose(estimation.bce_loss(logits, core, 2.0), 2 * estimation.bce_loss(logits, core))
    assert torch.allclose(estimation.bce_loss(logits, free, 2.0), estimation.bce_loss(logits, free))


def test_front_offsets_are_positive_where_the_estimate_lies_behind_the_core() -> None:
    """An estimate two pixels behind the true front is under-cover (+2 px on every row with
    core); two pixels ahead is over-cover (−2 px)."""
    image, scene = ImageConfig(), SceneConfig()
    true, behind, ahead = np.zeros((3, 1, image.resolution, image.resolution), bool)
    true[0, :, 30:], behind[0, :, 32:], ahead[0, :, 28:] = True, True, True
    h = (image.x_range[1] - image.x_range[0]) / image.resolution
    assert np.allclose(estimation.front_offsets(behind, true, image, scene), 2 * h)
    assert np.allclose(estimation.front_offsets(ahead, true, image, scene), -2 * h)


def test_json_keys_of_the_training_stages(trained: tuple[Store, dict]) -> None:
    store, _ = trained
    metrics = store.open("estimator@v1").attrs["metrics"]
    for split in ("eval", "ood"):
        assert set(metrics[split]["iou"]) == {"0", "3", "5", "9"}
        assert set(metrics[split]["front_error_mm"]) == {"0", "3", "5", "9"}
        for k, under in metrics[split]["under_cover_mm"].items():
            assert 0 <= under <= metrics[split]["front_error_mm"][k]
        assert split in metrics["prior"]
    validation = store.open("policy@v1").attrs["validation"]
    assert set(validation["eval"]) == {"0", "0.005", "0.01", "0.015", "0.02"}
    assert set(validation["eval"]["0"]) == {"collision_free", "cut_geometric", "mean_clearance_mm"}


def _roboninja(*args: str) -> list[str]:
    return [str(Path(sys.executable).with_name("roboninja")), *args]


@pytest.mark.parametrize("stage", ["train-estimator", "train-policy"])
def test_killed_training_resumes_to_the_same_weights(
    trained: tuple[Store, dict], tmp_path: Path, stage: str
) -> None:
    """SIGKILL once a checkpoint exists; rerunning resumes from it and commits exactly the weights
    of an uninterrupted run (same seed, same machine)."""
    source, _ = trained
    copies = {}
    for name in ("killed", "clean"):
        copies[name] = tmp_path / name
        subprocess.run(["cp", "-r", str(source.root), str(copies[name])], check=True)
    args = ["--preset", "tiny", "--epochs", "40", "--json"]
    args += ["--data", "policy-data@v1"] if stage == "train-policy" else []
    proc = subprocess.Popen(
        _roboninja(stage, *args, "--data-dir", str(copies["killed"])),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    runs = copies["killed"] / RUNS_DIR
    deadline = time.time() + 300
    while time.time() < deadline and not list(runs.glob(f"{stage}-*/checkpoint.pt")):
        assert proc.poll() is None, proc.stderr.read().decode()[-2000:]
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(30)
    kind = "estimator" if stage == "train-estimator" else "policy"
    n_before = len(Store(copies["killed"]).versions(kind))
    resumed = subprocess.run(
        _roboninja(stage, *args, "--data-dir", str(copies["killed"])), capture_output=True, text=True
    )
    clean = subprocess.run(
        _roboninja(stage, *args, "--data-dir", str(copies["clean"])), capture_output=True, text=True
    )
    assert resumed.returncode == 0 and clean.returncode == 0, resumed.stderr[-2000:] + clean.stderr[-2000:]
    a = Store(copies["killed"]).open(json.loads(resumed.stdout)["ref"])
    b = Store(copies["clean"]).open(json.loads(clean.stdout)["ref"])
    assert len(Store(copies["killed"]).versions(kind)) == n_before + 1
    assert a.attrs["resumed_from_epoch"] > 0 and b.attrs["resumed_from_epoch"] == 0
    for name in a.attrs["tensors"]:
        assert np.array_equal(a.group[f"weights/{name}"][...], b.group[f"weights/{name}"][...]), name
    assert not list(runs.glob(f"{stage}-*"))  # the run area is gone once committed


def test_a_policy_seed_is_its_own_version(trained: tuple[Store, dict], cli, tmp_path: Path) -> None:
    """--seed on an imitation policy: a new version with that seed in its params and other
    weights; the same seed again reuses it."""
    source, _ = trained
    root = tmp_path / "store"
    subprocess.run(["cp", "-r", str(source.root), str(root)], check=True)
    args = ("train-policy", "--data", "policy-data@v1", "--preset", "tiny", "--data-dir", root)
    zero, one = cli.json(*args, "--seed", "0"), cli.json(*args, "--seed", "1")
    store = Store(root)
    a, b = store.open(zero["ref"]), store.open(one["ref"])
    assert a.ref != b.ref
    assert a.attrs["params"]["training"]["seed"] == 0 and b.attrs["params"]["training"]["seed"] == 1
    first = a.attrs["tensors"][0]
    assert not np.array_equal(a.group[f"weights/{first}"][...], b.group[f"weights/{first}"][...])
    assert cli.json(*args, "--seed", "1")["ref"] == b.ref


def test_bad_inputs(trained: tuple[Store, dict], cli, tmp_path: Path) -> None:
    store, _ = trained
    d = store.root
    other = tmp_path / "other"
    subprocess.run(["cp", "-r", str(d), str(other)], check=True)
    gen_cores.run(
        Store(other), dataclasses.replace(presets.cores(Preset.tiny), seed=5), SceneConfig()
    )  # cores@v2
    one_line_error(
        cli("augment-tolerance", "--demos", "demos@v1", "--cores", "cores@v2", "--data-dir", other),
        "optimized on cores@v1",
    )
    csv = tmp_path / "c.csv"
    csv.write_text("0.46,0.05\n0.54,0.05\n0.54,0.13\n0.46,0.13\n")
    assert cli("import-cores", csv, "--data-dir", other, "--resolution", "32").exit_code == 0  # cores@v3
    one_line_error(cli("train-estimator", "--cores", "cores@v3", "--data-dir", other), "no train split")
    one_line_error(cli("train", "--cores", "cores@v3", "--data-dir", other), "no train split")
    gen_cores.run(
        Store(other),
        dataclasses.replace(
            presets.cores(Preset.tiny),
            image=dataclasses.replace(presets.cores(Preset.tiny).image, resolution=16),
        ),
        SceneConfig(),
    )  # cores@v4, 16 px
    small = cli.json("train-estimator", "--preset", "tiny", "--cores", "cores@v4", "--data-dir", other)
    one_line_error(
        cli(
            "train",
            "--preset",
            "tiny",
            "--cores",
            "cores@v1",
            "--estimator",
            small["ref"],
            "--data-dir",
            other,
        ),
        "16",
        "32",
    )
    one_line_error(cli("train", "--workers", "2", "--evaluate-ahead", "lab", "--data-dir", d), "'lab'")
    one_line_error(cli("train", "--evaluate-ahead", "mpm", "--data-dir", d), "--workers 2")
    one_line_error(cli("train-policy", "--data", "demos@v1", "--data-dir", d), "'demos' dataset")
    one_line_error(cli("train-estimator", "--device", "tpu", "--data-dir", d), "--device")
    one_line_error(cli("train-estimator", "--epochs", "0", "--data-dir", d), "epochs")
    one_line_error(cli("train-estimator", "--shapes", "ellipse", "--data-dir", d), "spline3, broad")
    one_line_error(cli("train-estimator", "--core-weight", "0", "--data-dir", d), "core weight")
    one_line_error(cli("train-estimator", "--contacts", "grid", "--data-dir", d), "contour, rollout")
    one_line_error(cli("augment-tolerance", "--tolerance-range", "-1", "--data-dir", d), "tolerance range")
    one_line_error(cli("data", "import", tmp_path, "--data-dir", other), "no config.json")


def test_tensorboard_event_files_are_written(cli, fresh_store: Store, tmp_path: Path) -> None:
    gen_cores.run(fresh_store, presets.cores(Preset.tiny), SceneConfig())
    logs = tmp_path / "tb"
    result = cli.json(
        "train-estimator",
        "--preset",
        "tiny",
        "--epochs",
        "2",
        "--tensorboard",
        logs,
        "--data-dir",
        fresh_store.root,
    )
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    [run] = list(logs.iterdir())
    run_attr = fresh_store.open(result["ref"]).attrs["run"]
    assert run.name == f"train-estimator-{run_attr['id']}" and run_attr["tensorboard"] == str(run)
    events = EventAccumulator(str(run))
    events.Reload()
    for tag in ("loss/train", "loss/val", "iou/val"):  # the validation curve: a fixed eval batch
        assert [s.step for s in events.Scalars(tag)] == [1, 2], tag
    assert 0.0 <= events.Scalars("iou/val")[-1].value <= 1.0
    hparams = EventAccumulator(str(run), size_guidance={"tensors": 0})
    hparams.Reload()
    assert "_hparams_/session_start_info" in hparams.summary_metadata  # the HPARAMS tab's record


def test_the_broad_family_is_valid_new_and_never_an_ood_generator(tiny_store: Store) -> None:
    """The estimator's broader shapes: 3 in 4 in-distribution (the train split's streams continued),
    1 in 4 from BROAD_FAMILY, each a valid core, the same on every call, none an eval or OOD core."""
    cores = CoreSet(tiny_store.open("cores@latest"))
    broad = train_estimator._extra_pool_cores(cores, 16, "broad")
    spline = train_estimator._extra_pool_cores(cores, 8, "spline3")
    assert len(broad) == 16 and broad[0].tobytes() == spline[0].tobytes()
    assert broad[2].tobytes() == spline[2].tobytes() and broad[4].tobytes() == spline[3].tobytes()
    again = train_estimator._extra_pool_cores(cores, 16, "broad")
    assert all(a.tobytes() == b.tobytes() for a, b in zip(broad, again, strict=True))
    scene = cores.scene
    for contour in broad:
        validate_core(contour, scene)
    held = {cores.contour(i).tobytes() for i in range(len(cores)) if cores.split(i) != "train"}
    assert not held & {c.tobytes() for c in broad}
    free = [c for c in broad[3::4] if c[:, 0].max() < 0.55]  # blobs and polygons leave the back wall
    assert len(free) == 2  # indices 11 and 15: a blob and a polygon
    assert set(BROAD_FAMILY).isdisjoint(OOD_CATEGORIES)
    with pytest.raises(ValueError, match="shapes"):
        EstimatorSettings(TrainConfig(), shapes="ellipse")


def test_the_adaptive_policy_is_not_committed_after_a_failed_one() -> None:
    """`roboninja train --workers 2` commits the adaptive policy (`policy@latest`) only once the
    RL and non-adaptive jobs have ended well: a failed one would be retrained by a rerun and
    become `policy@latest` instead."""
    train._wait_committed({"rl": True, "non_adaptive": True}, ("rl", "non_adaptive"))
    with pytest.raises(NinjaError, match="non_adaptive policy failed"):
        train._wait_committed({"rl": True, "non_adaptive": False}, ("rl", "non_adaptive"))


def test_the_cosine_schedule_falls_from_lr_to_zero_by_the_step_alone() -> None:
    """A function of the global step, so a resumed training (the tiny estimator is cosine:
    `test_killed_training_resumes_to_the_same_weights`) continues the same schedule."""
    config = TrainConfig(epochs=4, steps_per_epoch=5, lr=1e-3, lr_schedule="cosine")
    assert config.lr_at(0) == pytest.approx(1e-3)
    assert config.lr_at(10) == pytest.approx(5e-4)
    assert config.lr_at(19) < 1e-5
    assert TrainConfig(lr=2e-4).lr_at(17) == 2e-4
    with pytest.raises(ValueError, match="lr schedule"):
        TrainConfig(lr_schedule="step")
