"""Stage deploy: the learned policy on a UR5 (or its digital twin) → a `runs` version.

The same executor, estimator and policy as `evaluate` drive a `RobotEnv`: the controller runs
the arm in its own process, the load-cell client inside it turns force into collisions and
stops the arm on a collision or a silent sensor. Every cut (one per core and cut angle) logs
each move's scene target, robot command and measured pose, every sensor sample and control
tick, the collision events, the estimator's masks and the tolerance, and the paper's Table II
metrics. Whatever ends a run — the policy finished, the sensor went silent, an exception in
the policy or the estimator — the robot is stopped first, then the cuts made so far are
committed with the reason, then the error is reported.

Resumable like evaluate: each finished cut is saved at once as a part of a run area
(`ninja_cli.store.runs.RunDir`) keyed by everything that determines the cuts (robot, world,
method, models, cores, angles, config, loop, precision), so a deploy killed outright (SIGKILL,
a power cut: nothing gets to commit) loses only the cut in progress: the same command again
reuses the finished cuts, makes the rest, and commits all of them as one `runs` version, the
same as an uninterrupted run. The area is removed once a run has committed every cut.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from ninja_cli import kinematics
from ninja_cli.config import SceneConfig, to_params
from ninja_cli.datasets.coreset import CoreSet
from ninja_cli.datasets.episodes import episode_arrays, episode_from, write_episodes
from ninja_cli.datasets.models import image_of, network_from_payload, network_payload
from ninja_cli.errors import ConfigError, NinjaError
from ninja_cli.evaluation.closed_loop import OUTCOMES, ClosedLoop, Episode, LoopConfig, estimator_fn
from ninja_cli.evaluation.episode_metrics import METRIC_NAMES, episode_metrics
from ninja_cli.evaluation.factory import build_method, method_payload, resolve_models
from ninja_cli.hardware.calibration import DeployConfig, Transform, Workspace
from ninja_cli.learning.nets.precision import Precision, resolve
from ninja_cli.store import Store, writer
from ninja_cli.store.runs import RunDir

ROBOTS = ("sim", "ur5")
WORLDS = ("geometric", "mpm")
RUN_OUTCOMES = (*OUTCOMES, "stopped")
CUT_METRICS = (  # per cut in the summary; energies and the physical cut with the twin's mpm world only
    "completion",
    "cut_mass",
    "collision_ratio",
    "collisions",
    "moves",
    "energy_mean",
    "energy_max",
    "cut_physical",
)
DEPLOY_METHODS = ("roboninja", "non_adaptive")  # the learned policies; the paper ran these two on the robot


@dataclass
class Cut:
    """One executed cut and everything logged during it."""

    core_index: int
    angle: float
    episode: Episode
    reason: str
    metrics: dict[str, float]
    moves: dict[str, np.ndarray]
    log: dict[str, Any]


@dataclass
class DeploySummary:
    ref: str
    robot: str
    completion: float | None
    cut_mass: float | None  # None for an object whose core is unknown (weigh it)
    collisions: float | None  # the collision ratio: collisions per executed move, as Table II
    stop_reason: str
    cuts: list[dict[str, Any]] = field(default_factory=list)
    seconds: float = 0.0
    resumed: int = 0  # cuts reused from the parts of an interrupted run with the same identity


def parse_angles(text: str) -> list[float]:
    try:
        angles = [float(a) for a in text.split(",") if a.strip()]
    except ValueError:
        raise ConfigError(f"--angles takes a comma list of degrees, e.g. -45,0,45; got {text!r}") from None
    if not angles or any(abs(a) > 90 for a in angles):
        raise ConfigError(f"--angles must be 1 or more angles within ±90 degrees, got {text!r}")
    return angles


def check_floor(config: DeployConfig, scene: SceneConfig) -> None:
    """The scene's board must map at or above the terminate height, or a finished cut would go into
    the printed base (or the board)."""
    board = Transform(config.transform).scene_to_robot(np.array([*scene.meat_lower, 0.0]))[0, 2]
    if board < config.cut.terminate_height - 1e-9:
        raise ConfigError(
            f"the scene's board (y = {scene.meat_lower[1]}) maps to z = {board:.4f} m, below "
            f"[cut] terminate_height = {config.cut.terminate_height} m: fix [transform] origin"
        )


@dataclass
class Plan:
    """The robot poses a dry run would command, per cut angle."""

    angle: float
    poses: np.ndarray  # (N, 6) reset, every move of the planned cut, the retreat
    labels: list[str]
    inside: np.ndarray  # (N,) bool


def plan(
    config: DeployConfig,
    scene: SceneConfig,
    method: Any,
    estimate: Callable,
    contour: np.ndarray | None,
    angles: list[float],
    loop: LoopConfig,
) -> list[Plan]:
    """The cut the policy makes in the geometric env (against `contour`, or no core), through the
    calibration transform for each angle, checked against the workspace box; connects to nothing."""
    from ninja_cli.evaluation.envs.geometric import GeometricEnv

    check_floor(config, scene)
    episode = ClosedLoop(method, GeometricEnv(scene), estimate, [contour], scene, loop).run()[0]
    start = kinematics.start_pose(scene)
    workspace = Workspace(config.workspace)
    plans = []
    for angle in angles:
        transform = Transform(config.transform, angle)
        poses = transform.scene_to_robot(np.concatenate([start[None], episode.poses]))
        retreat = poses[-1].copy()
        retreat[:3] += retreat_offset(config, angle)
        poses = np.concatenate([poses, retreat[None]])
        labels = ["reset"] + ["forward" if m == 0 else "retract" for m in episode.move] + ["retreat"]
        inside = workspace.contains(poses)
        forward = np.array([label == "forward" for label in labels])
        for k in range(2 if config.slicing.amplitude > 0 else 0):  # a slicing stroke each way
            stroked = poses.copy()
            stroked[:, :3] += transform.slicing_offset(k)
            inside &= ~forward | workspace.contains(stroked)
        plans.append(Plan(angle, poses, labels, inside))
    return plans


def retreat_offset(config: DeployConfig, angle: float) -> np.ndarray:
    """The `[cut] retreat` offset, turned with the cut about the vertical axis."""
    a = np.deg2rad(angle)
    c, s = np.cos(a), np.sin(a)
    x, y, z = config.cut.retreat
    return np.array([c * x - s * y, s * x + c * y, z])


def select_contours(
    store: Store, cores_ref: str | None, indices: list[int] | None, split: str | None
) -> tuple[CoreSet | None, list[int], list[np.ndarray | None]]:
    """(the cores, the indices chosen, their contours): a split's cores, the `indices` asked for, or
    core 0; without cores one unknown core (index -1, no contour), as a real board holds."""
    if cores_ref is None:
        return None, [-1], [None]
    cores = CoreSet(store.open(cores_ref, expect_kind="cores", verify=True))
    if split:
        chosen = cores.indices(split=split)
        if not chosen:
            raise NinjaError(f"{cores.dataset.ref} has no {split!r} cores")
    else:
        chosen = indices or [0]
    bad = [i for i in chosen if not 0 <= i < len(cores)]
    if bad:
        raise NinjaError(f"{cores.dataset.ref} has {len(cores)} cores; --index {bad[0]} is out of range")
    return cores, chosen, [cores.contour(i) for i in chosen]


def load_policy(
    store: Store,
    method: str,
    estimator_ref: str,
    policy_ref: str | None,
    image_of_cores,
    scene: SceneConfig,
    precision: Precision = Precision.fp32,
):
    """The method and the batched estimator, as `evaluate` builds them (`precision` resolved)."""
    from ninja_cli.learning.estimation import Estimator

    if method not in DEPLOY_METHODS:
        raise NinjaError(
            f"deploy runs a learned policy: --method {' or '.join(DEPLOY_METHODS)}, got {method!r}"
        )
    if policy_ref and method != "roboninja":
        raise NinjaError(
            f"--policy picks RoboNinja's adaptive policy; --method {method} runs the latest of its kind"
        )
    if image_of_cores is None:  # an object with no known core: the models only need to agree
        image_of_cores = image_of(store.open(estimator_ref, expect_kind="estimator").attrs)
    models = resolve_models(store, [method], estimator_ref, policy_ref, image_of_cores)
    image = image_of(models.estimator.attrs)
    est = Estimator(network_from_payload(network_payload(models.estimator)), image, precision=precision)
    built = build_method(method, method_payload(method, models), models.key(method), image, scene, precision)
    return models, image, built, estimator_fn(est, image)


def run(
    store: Store,
    robot: str,
    config: DeployConfig,
    *,
    controller_factory: Callable[[], Any],
    cores_ref: str | None = None,
    indices: list[int] | None = None,
    split: str | None = None,
    angles: list[float] | None = None,
    method: str = "roboninja",
    estimator_ref: str = "estimator@latest",
    policy_ref: str | None = None,
    world: str = "geometric",
    loop: LoopConfig | None = None,
    precision: Precision | str = Precision.auto,
    on_move: Callable[[str, int], None] | None = None,
) -> DeploySummary:
    """Cut each chosen core at each angle; commit a `runs` version even when a stop ends it early.

    `controller_factory()` returns an unstarted controller (`ninja_cli.hardware.ur5.Controller`
    over the UR5 or the twin); it is started here and always closed here."""
    from ninja_cli.evaluation.envs.robot import RobotEnv, RobotStop

    t0 = time.perf_counter()
    if robot not in ROBOTS:
        raise NinjaError(f"unknown robot {robot!r}; choose from {', '.join(ROBOTS)}")
    if world not in WORLDS:
        raise NinjaError(f"unknown world {world!r}; choose from {', '.join(WORLDS)}")
    loop = loop or LoopConfig()
    angles = angles or list(config.cut.angles_deg)
    cores, chosen, contours = select_contours(store, cores_ref, indices, split)
    scene = cores.scene if cores is not None else SceneConfig()
    check_floor(config, scene)
    used = resolve(precision, "cpu")
    models, image, the_method, estimate = load_policy(
        store, method, estimator_ref, policy_ref, cores.image if cores is not None else None, scene, used
    )
    world_env = None
    if robot == "sim" and world == "mpm":
        from ninja_cli.config import Preset
        from ninja_cli.evaluation.envs.mpm import MpmEnv

        world_env = MpmEnv.from_preset(scene, Preset.quick, 1)
    run_dir = RunDir(
        store,
        "deploy",
        _identity(robot, world, method, models, cores, chosen, angles, config, loop, used, scene),
    )
    done = run_dir.done()
    plan = [(c, contour, a) for c, contour in zip(chosen, contours, strict=True) for a in angles]
    controller = controller_factory()
    cuts: list[Cut] = []
    resumed = 0
    started = False
    failure: str | None = None
    threads = torch.get_num_threads()
    # leave a core to the control loop: with every core in torch's pool, a policy step starved the
    # servo loop of the twin for up to 82 ms (10 ticks) on a 2-core machine
    torch.set_num_threads(max(1, (os.cpu_count() or 2) - 1))
    try:
        for n, (core_index, contour, angle) in enumerate(plan):
            key = f"cut{n:04d}"
            if key in done:
                cuts.append(_load_cut(run_dir, key, scene))
                resumed += 1
                continue
            if not started:  # at the first cut to make: a run whose cuts were all saved moves nothing
                controller.start()
                started = True
            env = RobotEnv(controller, config, scene, angle, world_env, twin=robot == "sim")
            closed = ClosedLoop(the_method, env, estimate, [contour], scene, loop)
            reason = ""
            label = f"core {core_index} at {angle:+g}°"
            try:
                closed.run(None if on_move is None else lambda moves, _done, at=label: on_move(at, moves))
            except RobotStop as e:
                reason = e.reason
            except KeyboardInterrupt:
                reason = "interrupted (Ctrl-C)"
                controller.stop(reason)
            except NinjaError as e:  # the controller refused or gave up on a move: its message says why
                reason = str(e)
                controller.stop(reason)
            except Exception as e:  # the policy, the estimator or the env failed: stop first
                reason = f"{type(e).__name__}: {e}"
                controller.stop(reason)
            episode = closed.episodes(unfinished="stopped")[0] if closed.states else None
            if episode is not None:
                reason = reason or episode.outcome
                cuts.append(_cut(core_index, angle, episode, reason, contour, scene, env, controller))
            if episode is None or episode.outcome == "stopped":
                failure = reason
                break
            _save_cut(run_dir, key, cuts[-1])  # before the retreat: a stop or a kill there loses nothing
            if episode.outcome == "complete":
                _retreat(controller, env, config, angle)
    except NinjaError as e:  # the controller could not start or refused a move
        failure = str(e)
    finally:
        controller.close()
        torch.set_num_threads(threads)
    summary = _commit(
        store, robot, world, config, cuts, models, cores, chosen, angles, loop, image, scene, method, used
    )
    summary.seconds = time.perf_counter() - t0
    summary.resumed = resumed
    if failure is None or not run_dir.done():  # committed in full, or nothing a rerun could reuse
        run_dir.remove()
    if failure:
        summary.stop_reason = failure
        raise DeployStopped(failure, summary)
    return summary


class DeployStopped(NinjaError):
    """A run ended by a stop; the cuts made so far are saved (`summary.ref`)."""

    def __init__(self, reason: str, summary: DeploySummary) -> None:
        where = f"; the run is saved as {summary.ref}" if summary.ref else "; no cut had started"
        super().__init__(f"deploy stopped: {reason}{where}")
        self.summary = summary


_ADDRESSES = {"robot": ("ip",), "sensor": ("host", "port", "key_file"), "twin": ("force_host", "force_port")}


def _identity(robot, world, method, models, cores, chosen, angles, config, loop, precision, scene) -> dict:
    """What determines a run's cuts, which its parts must share to be reused. The config's addresses
    and key file are left out: a sensor server restarted on another port makes the same cuts."""
    settings = config.to_dict()
    for section, keys in _ADDRESSES.items():
        settings[section] = {k: v for k, v in settings[section].items() if k not in keys}
    return {
        "robot": robot,
        "world": world if robot == "sim" else None,
        "method": method,
        "models": [models.estimator.as_parent(), *(ds.as_parent() for ds in models.policies.values())],
        "cores": cores.dataset.as_parent() if cores is not None else None,
        "chosen": chosen,
        "angles": angles,
        "config": settings,
        "loop": to_params(loop),
        "precision": precision.value,
        "scene": to_params(scene),
    }


def _save_cut(run_dir: RunDir, key: str, cut: Cut) -> None:
    """One finished cut as a run part (written atomically: a kill mid-write leaves no part)."""
    log = {k: v for k, v in cut.log.items() if k != "events"}
    arrays = {f"episode_{k}": v for k, v in episode_arrays(cut.episode).items()} | cut.moves | log
    arrays["metrics"] = np.array([cut.metrics[k] for k in METRIC_NAMES], np.float64)
    meta = {
        "core_index": cut.core_index,
        "angle": cut.angle,
        "reason": cut.reason,
        "events": [[float(t), str(k), str(d)] for t, k, d in cut.log.get("events", [])],
    }
    run_dir.save_part(key, arrays, meta)


def _load_cut(run_dir: RunDir, key: str, scene: SceneConfig) -> Cut:
    arrays, meta = run_dir.load_part(key)
    episode = episode_from(
        {k.removeprefix("episode_"): v for k, v in arrays.items() if k.startswith("episode_")}, scene
    )
    moves = {k: v for k, v in arrays.items() if k.startswith("move_")}
    log: dict[str, Any] = {k: v for k, v in arrays.items() if k.startswith(("tick_", "sensor_"))}
    log["events"] = [(t, kind, detail) for t, kind, detail in meta["events"]]
    metrics = dict(zip(METRIC_NAMES, arrays["metrics"].tolist(), strict=True))
    return Cut(meta["core_index"], meta["angle"], episode, meta["reason"], metrics, moves, log)


def _retreat(controller: Any, env: Any, config: DeployConfig, angle: float) -> None:
    """Lift the knife clear of the cut object (the original's +5 cm), sensor off."""
    pose = env.transform.scene_to_robot(env.pose)[0]
    pose[:3] += retreat_offset(config, angle)
    result = controller.move(pose, config.robot.reset_duration, False)
    if result.status == "stopped":
        raise NinjaError(f"stopped while retreating: {result.reason}")


def _cut(
    core_index: int,
    angle: float,
    episode: Episode,
    reason: str,
    contour: np.ndarray | None,
    scene: SceneConfig,
    env: Any,
    controller: Any,
) -> Cut:
    from ninja_cli.evaluation.episode_metrics import forward_path

    physical = None
    if env.world is not None and episode.stop:
        path = forward_path(
            kinematics.start_pose(scene), episode.poses[: episode.stop], episode.move[: episode.stop]
        )
        physical = env.physical_cut([path])
    metrics = episode_metrics(
        episode, contour, scene, float(physical[0]) if physical is not None else float("nan")
    )
    if contour is None:
        metrics["cut_mass"] = float("nan")  # an unknown object: the yield is weighed, not computed
    return Cut(core_index, angle, episode, reason, metrics, env.drain(), controller.log())


def _stack(rows: list[np.ndarray], shape: tuple[int, ...], dtype) -> np.ndarray:
    return np.concatenate(rows).astype(dtype) if rows else np.zeros((0, *shape), dtype)


def _commit(
    store, robot, world, config, cuts, models, cores, chosen, angles, loop, image, scene, method, precision
) -> DeploySummary:
    if not cuts:
        return DeploySummary("", robot, None, None, None, "no cut ran")
    eps = [c.episode for c in cuts]
    parents = [models.estimator, *models.policies.values()] + ([cores.dataset] if cores is not None else [])
    params = {
        "robot": robot,
        "world": world if robot == "sim" else None,
        "method": method,
        "cores": chosen,
        "angles": angles,
        "config": config.to_dict(),
        "loop": to_params(loop),
        "precision": precision.value,
        "started": time.strftime("%Y-%m-%dT%H:%M:%S"),  # every run is its own version, even a repeat
    }
    sensor_keys = ("t_recv", "seq", "t_sent", "raw", "value", "armed", "collision")
    sensor_types = (np.float64, np.int64, np.float64, np.int64, np.float64, bool, bool)
    with writer(store, "runs", stage="deploy", params=params, parents=parents) as w:
        write_episodes(w, eps, RUN_OUTCOMES, image.resolution)
        w.array("data/commanded", np.concatenate([c.moves["move_commanded"] for c in cuts]))
        w.array("data/measured", np.concatenate([c.moves["move_measured"] for c in cuts]))
        w.array("data/status", np.concatenate([c.moves["move_status"] for c in cuts]))
        w.array("data/t_start", np.concatenate([c.moves["move_t0"] for c in cuts]))
        w.array("data/t_end", np.concatenate([c.moves["move_t1"] for c in cuts]))
        w.array("meta/core_index", np.array([c.core_index for c in cuts], np.int64), compress=False)
        w.array("meta/angle", np.array([c.angle for c in cuts], np.float64), compress=False)
        w.array("meta/metrics", np.array([[c.metrics[k] for k in METRIC_NAMES] for c in cuts], np.float64))
        for key, dtype in zip(sensor_keys, sensor_types, strict=True):
            w.array(
                f"sensor/{key}", _stack([c.log.get(f"sensor_{key}", np.zeros(0)) for c in cuts], (), dtype)
            )
        w.array(
            "meta/sensor_ends",
            np.cumsum([len(c.log.get("sensor_seq", ())) for c in cuts]).astype(np.int64),
            compress=False,
        )
        w.array("tick/t", _stack([c.log["tick_t"] for c in cuts], (), np.float64))
        w.array("tick/commanded", _stack([c.log["tick_commanded"] for c in cuts], (6,), np.float64))
        w.array("tick/measured", _stack([c.log["tick_measured"] for c in cuts], (6,), np.float64))
        w.array("tick/period", _stack([c.log["tick_period"] for c in cuts], (), np.float64))
        w.array(
            "meta/tick_ends", np.cumsum([len(c.log["tick_t"]) for c in cuts]).astype(np.int64), compress=False
        )
        summary = _summary(robot, cuts)
        w.attrs.update(
            robot=robot,
            method=method,
            outcomes=list(RUN_OUTCOMES),
            statuses=["reached", "collision", "stopped"],
            metric_names=list(METRIC_NAMES),
            stop_reasons=[c.reason for c in cuts],
            events=[[[float(t), str(k), str(d)] for t, k, d in c.log.get("events", [])] for c in cuts],
            summary={k: v for k, v in summary.__dict__.items() if k not in ("cuts", "ref", "seconds")},
            image=to_params(image),
            scene=to_params(scene),
            config=config.to_dict(),
        )
    assert w.dataset is not None
    summary.ref = w.dataset.ref
    return summary


def _mean(values: list[float]) -> float | None:
    finite = [v for v in values if np.isfinite(v)]
    return float(np.mean(finite)) if finite else None


def _finite(value: float) -> float | None:
    return float(value) if np.isfinite(value) else None


def _summary(robot: str, cuts: list[Cut]) -> DeploySummary:
    rows = [
        {
            "core_index": c.core_index,
            "angle": c.angle,
            "outcome": c.episode.outcome,
            "stop_reason": c.reason,
            **{k: _finite(c.metrics[k]) for k in CUT_METRICS},
        }
        for c in cuts
    ]
    reasons = sorted({c.reason for c in cuts})
    return DeploySummary(
        "",
        robot,
        completion=_mean([c.metrics["completion"] for c in cuts]),
        cut_mass=_mean([c.metrics["cut_mass"] for c in cuts]),
        collisions=_mean([c.metrics["collision_ratio"] for c in cuts]),
        stop_reason=reasons[0] if len(reasons) == 1 else ", ".join(reasons),
        cuts=rows,
    )
