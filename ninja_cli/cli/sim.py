"""`roboninja sim …`: run, check and time the differentiable cutting simulator."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Annotated

import numpy as np
import typer
from rich.table import Table

from ninja_cli import presets
from ninja_cli.cli.console import emit_json, err, out, progress_bars, user_errors
from ninja_cli.cli.options import DataDir, JsonOut, open_store
from ninja_cli.config import Preset
from ninja_cli.errors import ConfigError, NinjaError, RefError

app = typer.Typer(help="Run, check and time the differentiable MPM cutting simulator.", no_args_is_help=True)

Dim = Annotated[int, typer.Option("--dim", help="2 (plane strain) or 3.")]
PresetOpt = Annotated[Preset, typer.Option(help="Resolution: tiny (tests), quick, paper.")]
Arch = Annotated[str, typer.Option(help="cpu, or cuda where a GPU is present.")]


def _check_arch(arch: str) -> None:
    from ninja_cli.sim import runtime

    if arch not in ("cpu", "cuda"):
        raise ConfigError(f"--arch must be cpu or cuda, got {arch}")
    runtime.check_arch(arch)


def _config(preset: Preset, dim: int, precision: str, arch: str):

    if dim not in (2, 3):
        raise ConfigError(f"--dim must be 2 or 3, got {dim}")
    if precision not in ("f32", "f64"):
        raise ConfigError(f"--precision must be f32 or f64, got {precision}")
    _check_arch(arch)
    return dataclasses.replace(presets.simulator(preset, dim), precision=precision, arch=arch)


def _contour(core: str, index: int, data_dir: Path | None) -> np.ndarray | None:
    if core.lower() == "none":
        return None
    from ninja_cli.datasets.coreset import CoreSet

    cores = CoreSet(open_store(data_dir).open(core, expect_kind="cores", verify=True))
    if not 0 <= index < len(cores):
        raise RefError(f"{cores.dataset.ref} has {len(cores)} cores; --index {index} is out of range")
    return cores.contour(index)


def _trajectory(spec: str):
    from ninja_cli.config import SceneConfig
    from ninja_cli.sim import trajectories

    scene = SceneConfig()
    if spec == "straight":
        return trajectories.straight(scene)
    if spec == "init":
        return trajectories.initial_design(scene)
    path = Path(spec)
    if path.suffix.lower() != ".json":
        raise NinjaError(f"--trajectory {spec}: use straight, init, or a .json file")
    return trajectories.load(path)


@app.command("rollout")
def rollout(
    core: Annotated[
        str, typer.Option(help="Cores dataset reference, or 'none' for a block without a core.")
    ] = "cores@latest",
    index: Annotated[int, typer.Option(help="Which core of the dataset.")] = 0,
    trajectory: Annotated[
        str, typer.Option(help="straight, init (the paper's collision-free start) or a JSON file.")
    ] = "init",
    dim: Dim = 2,
    preset: PresetOpt = Preset.quick,
    precision: Annotated[str, typer.Option(help="f32 or f64.")] = "f32",
    arch: Arch = "cpu",
    out_file: Annotated[
        Path | None, typer.Option("--out", help="Picture of the cut: .png (strip) or .gif (animation).")
    ] = None,
    data_dir: DataDir = None,
    json_out: JsonOut = False,
) -> None:
    """Cut one core with a knife path; print per-step energy and cut mass, draw the cut.

    Example: roboninja sim rollout --core cores@latest --index 0 --out cut.png
    """
    from ninja_cli.sim import render
    from ninja_cli.sim import run as sim_run

    with user_errors():
        if out_file is not None and out_file.suffix.lower() not in (".png", ".gif"):
            raise NinjaError(f"--out {out_file}: use a .png or .gif file name")
        config = _config(preset, dim, precision, arch)
        contour = _contour(core, index, data_dir)
        start, actions = _trajectory(trajectory)
        err.print(
            f"simulating {len(actions)} actions × {config.substeps_per_action} substeps ({config.dim}D)…"
        )
        with progress_bars() as bars:
            summary = sim_run.rollout(
                config,
                contour,
                start,
                actions,
                n_frames=5 if out_file is None or out_file.suffix == ".png" else 31,
                on_step=lambda done, total: bars("simulating", done, total),
            )
        if out_file is not None:
            try:
                if out_file.suffix.lower() == ".gif":
                    render.save_gif(out_file, config, summary.frames, contour)
                else:
                    render.save_strip(out_file, config, summary.frames, contour, np.array(summary.energy))
            except OSError as e:
                raise NinjaError(f"--out {out_file}: cannot write it ({e.strerror})") from None
    result = summary.public() | {
        "core": core,
        "index": index,
        "trajectory": trajectory,
        "picture": str(out_file) if out_file else None,
    }
    if json_out:
        emit_json(result)
        return
    table = Table("step", "energy")
    for i, e in enumerate(summary.energy, start=1):
        table.add_row(str(i), f"{e:.4f}")
    out.print(table)
    out.print(
        f"total energy {summary.total_energy:.3f}, mean {summary.mean_energy:.3f}, max {summary.max_energy:.3f} "
        f"per step; cut mass ratio: geometric {summary.geometric_cut_ratio:.3f}, physical "
        f"{summary.physical_cut_ratio:.3f}; {summary.particles} particles, {summary.seconds:.1f} s"
    )
    if out_file:
        out.print(f"picture written to {out_file}")


@app.command("grad-check")
def grad_check(
    dim: Dim = 2,
    preset: PresetOpt = Preset.tiny,
    core: Annotated[str, typer.Option(help="'none' (default) or a cores reference to cut near.")] = "none",
    index: Annotated[int, typer.Option(help="Which core, with --core.")] = 0,
    arch: Arch = "cpu",
    data_dir: DataDir = None,
    json_out: JsonOut = False,
) -> None:
    """Compare autodiff gradients of the energy with central finite differences (f64).

    Example: roboninja sim grad-check --dim 2 --json
    """
    from ninja_cli.sim import run as sim_run

    with user_errors():
        config = _config(preset, dim, "f64", arch)
        contour = _contour(core, index, data_dir)
        err.print(f"checking {dim}D gradients (the first run compiles the kernels)…")
        result = sim_run.grad_check(config, contour)
    if json_out:
        emit_json(result)
        return
    table = Table("component", "autodiff", "finite difference", "rel. error")
    for c in result.components:
        table.add_row(
            c["component"], f"{c['autodiff']:.6g}", f"{c['finite_difference']:.6g}", f"{c['rel_err']:.2e}"
        )
    out.print(table)
    out.print(f"max_rel_err {result.max_rel_err:.2e} ({result.compile_and_run_seconds:.1f} s)")


@app.command("bench")
def bench(
    with_3d_grad: Annotated[
        bool, typer.Option("--with-3d-grad", help="Also time the 3D gradient kernels' compile (minutes).")
    ] = False,
    arch: Arch = "cpu",
    json_out: JsonOut = False,
) -> None:
    """Throughput vs Taichi's mpm99 example, backward/forward cost, batching, memory, compile times.

    Each measurement runs in its own process. Example: roboninja sim bench --json
    """
    from ninja_cli.sim import bench as sim_bench

    with user_errors():
        _check_arch(arch)
        results = sim_bench.run_all(
            on_step=lambda what: err.print(f"[dim]benchmark: {what}…[/dim]"),
            with_3d_grad=with_3d_grad,
            arch=arch,
        )
    if json_out:
        emit_json(results)
        return
    t = results["throughput_2d_f32"]
    table = Table("measure", "value", "target")
    table.add_row("2D f32 particle-updates/s, ours", f"{t['ours']['particle_updates_per_s']:.3g}", "")
    table.add_row("2D f32 particle-updates/s, mpm99", f"{t['mpm99']['particle_updates_per_s']:.3g}", "")
    table.add_row("ratio ours / mpm99", f"{t['ratio_vs_mpm99']:.2f}", "≥ 0.7")
    table.add_row("backward / forward (per step)", f"{results['backward_over_forward']:.2f}", "≤ 3")
    tg = results["teacher_gradient"]
    table.add_row(
        "teacher: backward / forward, whole horizon",
        f"{tg['hand_whole_horizon']['backward_over_forward']:.2f}",
        "≤ 2",
    )
    table.add_row("teacher: gradient iteration per demo", f"{tg['iteration_per_demo_s']:.3f} s", "≤ 0.2 s")
    table.add_row("teacher: hand / Taichi's adjoint, time", f"{tg['hand_over_generated_time']:.2f}", "")
    table.add_row(
        "batch 8 / batch 1 time per step", f"{results['batch']['batch8_over_batch1_time']:.2f}", "≤ 3"
    )
    table.add_row(
        "batch 8 / batch 1, gradient step",
        f"{results['batch']['gradient_batch8_over_batch1_time']:.2f}",
        "≤ 3",
    )
    table.add_row("peak memory 60 / 10 actions", f"{results['memory']['ratio_60_over_10']:.2f}", "≤ 1.5")
    for preset, r in results["throughput_3d_f32"].items():
        table.add_row(
            f"3D {preset}: s per action ({r['particles']} particles)", f"{r['seconds_per_action']:.2f}", ""
        )
    for key, value in results["compile"].items():
        table.add_row(f"compile {key.removesuffix('_s')}", f"{value:.1f} s", "")
    out.print(table)
