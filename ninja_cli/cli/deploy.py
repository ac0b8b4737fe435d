"""`roboninja deploy`: the learned policy on a UR5, or on its digital twin, → a `runs` version."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer
from rich import box
from rich.table import Table

from ninja_cli.cli.console import emit_json, err, out, user_errors
from ninja_cli.cli.options import DataDir, JsonOut, PrecisionOpt, open_store, replace_checked
from ninja_cli.config import CORE_THRESHOLD, Precision
from ninja_cli.errors import ConfigError, NinjaError


def _host_port(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ConfigError(f"--sensor-host takes HOST:PORT, e.g. 192.168.0.174:23333; got {text!r}")
    return host, int(port)


def _indices(text: str | None) -> list[int] | None:
    if text is None:
        return None
    try:
        return [int(i) for i in text.split(",") if i.strip()]
    except ValueError:
        raise ConfigError(f"--index takes core indices, e.g. 3 or 0,1,2; got {text!r}") from None


def _config(
    robot: str,
    path: Path | None,
    robot_ip: str | None,
    sensor_host: str | None,
    sensor_key_file: Path | None = None,
):
    from ninja_cli.hardware.calibration import default_config_path, load_config

    config = load_config(path if path is not None else default_config_path(robot))
    if robot_ip is not None:
        config = dataclasses.replace(config, robot=dataclasses.replace(config.robot, ip=robot_ip))
    if sensor_host is not None:
        host, port = _host_port(sensor_host)
        config = dataclasses.replace(config, sensor={**config.sensor, "host": host, "port": port})
    if sensor_key_file is not None:
        config = dataclasses.replace(config, sensor={**config.sensor, "key_file": str(sensor_key_file)})
    return config


def _controller_factory(robot: str, config, scene):
    from ninja_cli.hardware.protocol import read_key
    from ninja_cli.hardware.ur5 import Controller, RTDEFactory, SensorFactory

    read_key(config.sensor["key_file"])  # a missing key fails now, before the models load
    sensor = SensorFactory(dict(config.sensor))
    if robot == "ur5":
        backend = RTDEFactory(config.robot.ip, config.robot.connect_timeout_s, config.robot.rate_hz)
    else:
        from ninja_cli.hardware.twin import TwinFactory

        backend = TwinFactory(config, scene, config.twin)
    return lambda: Controller(config, backend, sensor)


def deploy(
    robot: Annotated[
        str, typer.Option(help="ur5 (the real arm, through ur_rtde) or sim (the digital twin).")
    ],
    robot_ip: Annotated[
        str | None, typer.Option(help="The UR5's address. Default: robot.ip of --config.")
    ] = None,
    sensor_host: Annotated[
        str | None,
        typer.Option(
            help="HOST:PORT of `roboninja sensor serve` (the Pi, or the twin's server). Default: sensor.host and sensor.port of --config."
        ),
    ] = None,
    sensor_key_file: Annotated[
        Path | None,
        typer.Option(
            help="The sensor link's key (`roboninja sensor keygen`). Default: sensor.key_file of --config, else ~/.config/roboninja/sensor.key."
        ),
    ] = None,
    config: Annotated[
        Path | None,
        typer.Option(
            help="Deploy config (TOML: robot, transform, workspace, cut, slicing, sensor, twin). Default: the packaged ur5.toml or sim.toml."
        ),
    ] = None,
    dry_run: Annotated[
        bool,
        typer.Option(
            "--dry-run",
            help="Connect to nothing: print the planned robot poses and check them against the workspace box.",
        ),
    ] = False,
    cores: Annotated[
        str | None,
        typer.Option(
            help="The cores the object's core comes from (for the twin's world and the cut-mass metric). Default: cores@latest for sim, none for ur5."
        ),
    ] = None,
    index: Annotated[
        str | None, typer.Option(help="Which core(s) of --cores, e.g. 3 or 0,1,2 (default 0).")
    ] = None,
    split: Annotated[
        str | None, typer.Option(help="Instead of --index: every core of a split (eval, ood, custom).")
    ] = None,
    angles: Annotated[
        str | None,
        typer.Option(
            help="Cut the object from several directions, degrees about the vertical, e.g. -45,0,45. Default: cut.angles_deg of --config."
        ),
    ] = None,
    method: Annotated[str, typer.Option(help="roboninja (adaptive) or non_adaptive.")] = "roboninja",
    estimator: Annotated[str, typer.Option(help="State estimator version.")] = "estimator@latest",
    policy: Annotated[
        str | None,
        typer.Option(help="RoboNinja's (adaptive) policy version. Default: the latest adaptive one."),
    ] = None,
    world: Annotated[
        str,
        typer.Option(help="The twin's world: geometric, or mpm (adds simulated energy and physical cut)."),
    ] = "geometric",
    threshold: Annotated[
        float | None, typer.Option(help=f"S_thr, the estimator's mask threshold ({CORE_THRESHOLD}).")
    ] = None,
    max_moves: Annotated[
        int | None, typer.Option(help="Step cap per cut, retractions included (300).")
    ] = None,
    yes_move_the_robot: Annotated[
        bool,
        typer.Option(
            "--yes-move-the-robot", help="Required to move the real arm (--robot ur5 without --dry-run)."
        ),
    ] = False,
    precision: PrecisionOpt = Precision.auto,
    data_dir: DataDir = None,
    json_out: JsonOut = False,
) -> None:
    """Cut with the learned policy on a robot: the same closed loop, estimator and policy as
    `evaluate`, with collisions from the load cell → a `runs` version.

    `--robot sim` is the digital twin: a simulated arm whose world's contact force goes to a
    separate `roboninja sensor serve --source twin` (start it first) and comes back through the
    same UDP protocol, client, filter, threshold and watchdog as the Pi. A stop (silent sensor,
    an error in the policy, Ctrl-C) stops the arm first, then saves the run. Each finished cut
    is saved at once: after a kill, the same command again reuses them and makes the rest.

    Examples:
        roboninja sensor serve --source twin &   roboninja deploy --robot sim --split eval
        roboninja deploy --robot ur5 --dry-run --angles -45,0,45
        roboninja deploy --robot ur5 --config my-ur5.toml --yes-move-the-robot
    """
    from ninja_cli.evaluation.closed_loop import LoopConfig
    from stages import deploy as stage

    with user_errors():
        if robot not in stage.ROBOTS:
            raise ConfigError(f"--robot must be one of {', '.join(stage.ROBOTS)}, got {robot!r}")
        if robot == "ur5" and not dry_run and not yes_move_the_robot:
            raise ConfigError(
                "moving the real UR5 needs --yes-move-the-robot (check the poses first with --dry-run)"
            )
        cores_ref = cores if cores is not None else ("cores@latest" if robot == "sim" else None)
        _refuse_contradictions(robot, robot_ip, dry_run, cores_ref, _indices(index), split, world)
        loop = replace_checked(LoopConfig(), threshold=threshold, max_moves=max_moves)
        cfg = _config(robot, config, robot_ip, sensor_host, sensor_key_file)
        cut_angles = stage.parse_angles(angles) if angles is not None else list(cfg.cut.angles_deg)
        store = open_store(data_dir)
        if dry_run:
            _dry_run(
                store,
                cfg,
                cores_ref,
                _indices(index),
                method,
                estimator,
                policy,
                cut_angles,
                loop,
                precision,
                json_out,
            )
            return
        from ninja_cli.config import SceneConfig
        from ninja_cli.datasets.coreset import CoreSet

        scene = CoreSet(store.open(cores_ref, expect_kind="cores")).scene if cores_ref else SceneConfig()

        def on_move(label: str, moves: int) -> None:
            if not json_out and moves % 10 == 0:
                err.print(f"  {label}: {moves} moves", highlight=False)

        try:
            summary = stage.run(
                store,
                robot,
                cfg,
                controller_factory=_controller_factory(robot, cfg, scene),
                cores_ref=cores_ref,
                indices=_indices(index),
                split=split,
                angles=cut_angles,
                method=method,
                estimator_ref=estimator,
                policy_ref=policy,
                world=world,
                loop=loop,
                precision=precision,
                on_move=on_move,
            )
        except stage.DeployStopped as e:
            _report(e.summary, json_out)
            raise
    _report(summary, json_out)


def _refuse_contradictions(
    robot: str,
    robot_ip: str | None,
    dry_run: bool,
    cores_ref: str | None,
    indices: list[int] | None,
    split: str | None,
    world: str,
) -> None:
    """Options that one of the others would silently override are a user error, before anything loads."""
    if indices is not None and split is not None:
        raise ConfigError("--index and --split both choose the cores: give one of them")
    if (indices is not None or split is not None) and cores_ref is None:
        raise ConfigError("--index and --split choose cores of --cores: give --cores too, or neither")
    if dry_run and (split is not None or (indices is not None and len(indices) > 1)):
        raise ConfigError("--dry-run plans one core: choose it with a single --index")
    if robot == "ur5" and world != "geometric":
        raise ConfigError("--world is the digital twin's (--robot sim); the real arm cuts a real object")
    if robot == "sim" and robot_ip is not None:
        raise ConfigError("--robot-ip is the real arm's address; the digital twin (--robot sim) has none")


def _report(summary: Any, json_out: bool) -> None:
    if json_out:
        emit_json(
            {
                k: getattr(summary, k)
                for k in (
                    "ref",
                    "robot",
                    "completion",
                    "cut_mass",
                    "collisions",
                    "stop_reason",
                    "seconds",
                    "resumed",
                    "cuts",
                )
            }
        )
        return
    view = Table(title=f"deploy ({summary.robot}) → {summary.ref or 'nothing saved'}", title_justify="left")
    for name in ("core", "angle", "outcome", "collisions", "cut mass", "moves", "stop reason"):
        view.add_column(name, justify="left" if name in ("outcome", "stop reason") else "right")
    for c in summary.cuts:
        cut = "—" if c["cut_mass"] is None else f"{c['cut_mass']:.3f}"
        view.add_row(
            str(c["core_index"]),
            f"{c['angle']:+g}°",
            c["outcome"],
            f"{c['collisions']:.0f}",
            cut,
            f"{c['moves']:.0f}",
            c["stop_reason"],
        )
    out.print(view)
    if summary.resumed:
        err.print(f"{summary.resumed} finished cut(s) reused from an interrupted run", highlight=False)
    if summary.completion is not None:
        cut = "—" if summary.cut_mass is None else f"{summary.cut_mass:.3f}"
        out.print(
            f"completion {summary.completion:.3f}, cut mass {cut}, collision ratio {summary.collisions:.3f}"
        )


def _dry_run(
    store, cfg, cores_ref, indices, method, estimator, policy, angles, loop, precision, json_out
) -> None:
    from ninja_cli.config import SceneConfig
    from ninja_cli.learning.nets.precision import resolve
    from stages import deploy as stage

    core_set, chosen, contours = stage.select_contours(store, cores_ref, indices, None)
    scene = core_set.scene if core_set is not None else SceneConfig()
    _, _, the_method, estimate = stage.load_policy(
        store,
        method,
        estimator,
        policy,
        core_set.image if core_set is not None else None,
        scene,
        resolve(precision, "cpu"),
    )
    plans = stage.plan(cfg, scene, the_method, estimate, contours[0], angles, loop)
    outside = [(p.angle, i) for p in plans for i in np.nonzero(~p.inside)[0]]
    if json_out:
        emit_json(
            {
                "core": chosen[0],
                "safe": not outside,
                "workspace": {"min": list(cfg.workspace.min), "max": list(cfg.workspace.max)},
                "plans": [
                    {
                        "angle": p.angle,
                        "poses": p.poses.round(6).tolist(),
                        "labels": p.labels,
                        "inside": p.inside.tolist(),
                    }
                    for p in plans
                ],
            }
        )
    else:
        core = f"core {chosen[0]}" if chosen[0] >= 0 else "no core"
        for p in plans:
            lo, hi = p.poses[:, :3].min(0), p.poses[:, :3].max(0)
            view = Table(
                title=f"dry run ({core}), cut at {p.angle:+g}°: {len(p.labels)} poses, x {lo[0]:.3f}…{hi[0]:.3f}, "
                f"y {lo[1]:.3f}…{hi[1]:.3f}, z {lo[2]:.3f}…{hi[2]:.3f} m",
                title_justify="left",
                box=box.SIMPLE,
                pad_edge=False,
            )
            for name in ("#", "move", "x m", "y m", "z m", "rx", "ry", "rz", "in box"):
                view.add_column(name, justify="right", no_wrap=True)
            keep = sorted(
                {0, 1, len(p.labels) - 2, len(p.labels) - 1, *np.nonzero(~p.inside)[0][:5].tolist()}
            )
            for i in keep:
                view.add_row(
                    str(i),
                    p.labels[i],
                    *(f"{v:.3f}" for v in p.poses[i]),
                    "yes" if p.inside[i] else "[red]NO[/red]",
                )
            out.print(view)
        where = f"workspace box min {list(cfg.workspace.min)} max {list(cfg.workspace.max)}"
        verdict = "every pose is inside the" if not outside else "POSES OUTSIDE the"
        out.print(f"{verdict} {where}", highlight=False)
    if outside:
        raise NinjaError(
            f"{len(outside)} planned pose(s) leave the workspace box (first at angle {outside[0][0]:+g}°, step {outside[0][1]}); nothing was sent"
        )
