"""Learning-half benchmark: quality and time of train-estimator and both train-policy runs on
the quick preset, and the inference cost of one control step (estimator + policy, batch 1).

    python benchmarks/learning.py --data-dir data          # needs quick cores and demos there
    python benchmarks/learning.py --inference-only          # 64 px and 256 px inference only

Training goes through the CLI exactly as a user runs it (`--json`); the quality bar of the
learning issue is printed next to each number. Inference is timed for the quick (64 px) and
paper (256 px) networks, bf16 autocast against float32 in the same run (the ratio). Where bf16
is emulated (no bf16 units) "as shipped" is float32 and the bf16 column shows what it would cost.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

from ninja_cli import images, presets
from ninja_cli.config import ImageConfig, Precision, SceneConfig
from ninja_cli.learning.estimation import Estimator
from ninja_cli.learning.nets.policy import PolicyNet, PolicyNetConfig
from ninja_cli.learning.nets.precision import cpu_info, resolve
from ninja_cli.learning.nets.unet import UNet, UNetConfig
from ninja_cli.learning.policy_learning import CuttingPolicy


def control_step_ms(resolution: int, precision: Precision, repeats: int = 50) -> float:
    """Median ms of one control step: collision map → estimator → mask → distance → policy."""
    image = ImageConfig(resolution=resolution)
    estimator = Estimator(UNet(UNetConfig(resolution=resolution)), image, precision=precision)
    policy = CuttingPolicy(
        PolicyNet(PolicyNetConfig(resolution=resolution)), image, SceneConfig(), precision=precision
    )
    points = np.array([[0.47, 0.12], [0.48, 0.09]])
    pose = torch.tensor([[0.47, 0.15, 0.1]])
    tau = torch.tensor([0.005])
    times = []
    for i in range(repeats + 5):
        t0 = time.perf_counter()
        mask = estimator.estimate(points)
        distance = torch.as_tensor(images.distance_image(mask))[None]
        policy.act(distance, pose, tau)
        if i >= 5:
            times.append(time.perf_counter() - t0)
    return 1000 * float(np.median(times))


def inference() -> dict:
    rows = {}
    for resolution, budget in ((64, 5.0), (256, 40.0)):
        own, bf16, fp32 = (control_step_ms(resolution, Precision(p)) for p in ("auto", "bf16", "fp32"))
        rows[resolution] = {"ms": own, "bf16_ms": bf16, "fp32_ms": fp32, "budget_ms": budget}
        print(
            f"control step {resolution} px: {own:.2f} ms as shipped (budget {budget} ms); bf16 "
            f"{bf16:.2f} ms, all fp32 {fp32:.2f} ms (fp32/shipped {fp32 / own:.2f})"
        )
    return rows


def numerics(data_dir: str, steps: int = 300) -> None:
    """bf16 autocast vs float32 on the same seed and batches: the loss after `steps` steps and
    the time per step, for both networks (the check machine-notes.md asks for)."""
    import dataclasses

    from ninja_cli.datasets.coreset import CoreSet
    from ninja_cli.learning import estimation, policy_learning
    from ninja_cli.learning.nets.training import TrainConfig, fit
    from ninja_cli.store import Store
    from stages import train_estimator

    store = Store(data_dir)
    cores = CoreSet(store.open("cores@latest"))
    pool = train_estimator.build_train_pool(cores, 200)
    data_ds = store.newest("policy-data", kind="adaptive")
    data = policy_learning.PolicyData.load(data_ds.group, cores)
    rows, _ = data.split(0.1)
    cases = {
        "estimator": (
            lambda: UNet(UNetConfig(resolution=cores.image.resolution)),
            estimation.batch_maker(pool, cores.image),
            estimation.bce_loss,
            32,
        ),
        "policy": (
            lambda: PolicyNet(PolicyNetConfig(resolution=cores.image.resolution)),
            policy_learning.batch_maker(data, rows, cores.image, cores.scene),
            policy_learning.mse_loss,
            128,
        ),
    }
    for name, (make_net, make_batch, loss, batch) in cases.items():
        result = {}
        for bf16 in (False, True):
            torch.manual_seed(0)
            precision = "bf16" if bf16 else "fp32"
            config = TrainConfig(epochs=3, steps_per_epoch=steps // 3, batch_size=batch, precision=precision)
            config = dataclasses.replace(config, channels_last=True)
            t0 = time.perf_counter()
            history = fit(make_net(), config, make_batch, loss, device=torch.device("cpu"))
            result[bf16] = (history.train_loss, (time.perf_counter() - t0) / steps)
        (l32, t32), (l16, t16) = result[False], result[True]
        print(
            f"{name}: loss per epoch fp32 {[round(x, 4) for x in l32]}, bf16 {[round(x, 4) for x in l16]}; "
            f"{1000 * t32:.0f} vs {1000 * t16:.0f} ms/step (fp32/bf16 {t32 / t16:.2f})"
        )


def state_ablation(data_dir: str) -> None:
    """The quick adaptive policy as shipped (images only) against the same with the pose and τ
    also given as numbers (`PolicyNetConfig.state_inputs = 4`): same data, seed and steps."""
    from ninja_cli.config import Preset
    from ninja_cli.datasets.coreset import CoreSet
    from ninja_cli.learning import policy_learning
    from ninja_cli.learning.nets.training import fit
    from ninja_cli.store import Store

    store = Store(data_dir)
    data_ds = store.newest("policy-data", kind="adaptive")
    cores = CoreSet(store.open(f"cores@v{data_ds.attrs['parents'][1]['version']}"))
    data = policy_learning.PolicyData.load(data_ds.group, cores)
    rows, _ = data.split(0.1)
    config = presets.policy(Preset.quick).train
    for state_inputs in (0, 4):
        torch.manual_seed(config.seed)
        net = PolicyNet(PolicyNetConfig(resolution=cores.image.resolution, state_inputs=state_inputs))
        batches = policy_learning.batch_maker(data, rows, cores.image, cores.scene)
        fit(net, config, batches, policy_learning.mse_loss, device=torch.device("cpu"))
        policy = CuttingPolicy(net, cores.image, cores.scene)
        for split in ("eval", "ood"):
            v = policy_learning.validate(policy, cores, cores.indices(split), cores.scene)
            print(
                f"state_inputs={state_inputs} {split}: collision-free τ=0.005 {v['0.005']['collision_free']:.2f}, "
                f"cut τ=0 {v['0']['cut_geometric']:.3f}, clearance mm by τ "
                f"{[round(m['mean_clearance_mm'], 2) for m in v.values()]}"
            )


def _cli(*args: str) -> dict:
    exe = Path(sys.executable).with_name("roboninja")
    t0 = time.perf_counter()
    result = subprocess.run([str(exe), *args, "--json"], capture_output=True, text=True)
    if result.returncode:
        sys.exit(result.stderr)
    out = json.loads(result.stdout)
    out["wall_s"] = time.perf_counter() - t0
    return out


def training(data_dir: str) -> dict:
    """Train in a scratch store holding only the cores and demos, so no stage is skipped."""
    import shutil
    import tempfile

    scratch = Path(tempfile.mkdtemp(prefix="learning-bench-")) / "data"
    for kind in ("cores", "demos"):
        shutil.copytree(Path(data_dir) / kind, scratch / kind)
    d = ["--data-dir", str(scratch)]
    est = _cli("train-estimator", "--preset", "quick", "--no-resume", *d)
    e, p = est["metrics"]["eval"], est["metrics"]["prior"]["eval"]
    print(
        f"train-estimator {est['ref']}: {est['wall_s']:.0f} s (≤ 240); eval IoU k=5 {e['iou']['5']:.3f} (≥ 0.85), "
        f"front error k=5 {e['front_error_mm']['5']:.2f} mm vs prior {p['front_error_mm']['5']:.2f} mm "
        f"(ratio {e['front_error_mm']['5'] / p['front_error_mm']['5']:.2f}, ≤ 0.6)"
    )
    o = est["metrics"].get("ood")
    if o:
        print(
            f"  OOD: IoU k=5 {o['iou']['5']:.3f}, front error k=5 {o['front_error_mm']['5']:.2f} mm (report only)"
        )
    results = {"estimator": est}
    for kind, flag in (("adaptive", []), ("non_adaptive", ["--non-adaptive"])):
        data = _cli("augment-tolerance", "--preset", "quick", *flag, *d)
        pol = _cli("train-policy", "--preset", "quick", "--data", data["ref"], "--no-resume", *d)
        v = pol["validation"]["eval"]
        print(
            f"train-policy {kind} {pol['ref']}: {pol['wall_s']:.0f} s (≤ 240); collision-free τ=0.005 "
            f"{v['0.005']['collision_free']:.2f} (≥ 0.9), cut τ=0 {v['0']['cut_geometric']:.3f} (≥ 0.8), "
            f"clearance mm by τ {[round(v[t]['mean_clearance_mm'], 2) for t in v]}"
        )
        if "ood" in pol["validation"]:
            w = pol["validation"]["ood"]
            print(
                f"  OOD: collision-free τ=0.005 {w['0.005']['collision_free']:.2f}, cut τ=0 {w['0']['cut_geometric']:.3f}"
            )
        results[kind] = pol
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data-dir", default="data")
    parser.add_argument("--inference-only", action="store_true")
    parser.add_argument("--numerics", action="store_true", help="bf16 vs float32 training only")
    parser.add_argument("--state-ablation", action="store_true", help="policy with/without the state vector")
    args = parser.parse_args()
    torch.manual_seed(0)
    if args.numerics:
        numerics(args.data_dir)
        return
    if args.state_ablation:
        state_ablation(args.data_dir)
        return
    print(f"CPU: {cpu_info().describe()}; auto → {resolve('auto').value}")
    inference()
    if not args.inference_only:
        training(args.data_dir)


if __name__ == "__main__":
    main()
