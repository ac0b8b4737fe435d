"""The data contracts: which arrays and attributes each dataset kind must have.

Declared in one place so a reader can see every contract at once; readers validate against
them and say precisely what is missing, and writers are checked before commit.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import zarr

from ninja_cli.errors import SchemaError

SCHEMA_PREFIX = "roboninja."
COMMON_ATTRS = (
    "schema",
    "stage",
    "params",
    "parents",
    "package_version",
    "created",
    "content_hash",
    "manifest",
)


@dataclass(frozen=True)
class ArraySpec:
    dtype: str  # numpy dtype name, e.g. "float64"
    ndim: int
    since: int = 1  # the schema version that added it: older versions still read lack it


@dataclass(frozen=True)
class Schema:
    """One kind's contract at one version."""

    kind: str
    version: int
    arrays: dict[str, ArraySpec]
    attrs: tuple[str, ...] = ()
    older: tuple[int, ...] = ()  # older versions still read: they differ only by arrays added since
    regenerate: str = ""  # the command that writes this kind, named in error messages
    description: str = ""

    @property
    def name(self) -> str:
        return SCHEMA_PREFIX + self.kind


CORES = Schema(
    kind="cores",
    version=1,
    arrays={
        "contour/xy": ArraySpec("float64", 2),  # (P, 2) all contours concatenated, scene units
        "contour/ends": ArraySpec("int64", 1),  # (n,) end offset of core i's points in contour/xy
        "image/mask": ArraySpec("uint8", 3),  # (n, R, R) 1 inside the core
        "image/sdf": ArraySpec("float32", 3),  # (n, R, R) signed distance, negative inside
        "mesh/vertices": ArraySpec("float64", 2),  # (V, 3) extruded meshes concatenated
        "mesh/vertex_ends": ArraySpec("int64", 1),
        "mesh/faces": ArraySpec("int32", 2),  # (F, 3) indices local to each core's vertices
        "mesh/face_ends": ArraySpec("int64", 1),
        "meta/split": ArraySpec("int8", 1),  # index into attrs["splits"]
        "meta/category": ArraySpec("int8", 1),  # index into attrs["categories"]
        "meta/params": ArraySpec("float64", 2),  # (n, K) generating parameters, NaN-padded
    },
    attrs=("splits", "categories", "param_names", "image", "scene", "sources"),
    regenerate="roboninja gen-cores",
    description="core contours, masks, SDF images and extruded meshes",
)

DEMOS = Schema(
    kind="demos",
    version=1,
    arrays={
        # diffusion_policy ReplayBuffer layout: time-major, concatenated over episodes
        "data/pose": ArraySpec("float64", 2),  # (N, 3) knife pose before each action (x, y, θ)
        "data/action": ArraySpec("float64", 2),  # (N, 2) (θ_k, θ_v), radians
        "data/energy": ArraySpec("float64", 1),  # (N,) energy of each action step
        "meta/episode_ends": ArraySpec("int64", 1),
        "meta/core_index": ArraySpec("int64", 1),  # index into the parent cores dataset
        "meta/final_pose": ArraySpec("float64", 2),  # (n, 3)
        "meta/loss": ArraySpec("float64", 2),  # (n, K) final loss terms, names in attrs["terms"]
        "meta/cut_geometric": ArraySpec("float64", 1),
        "meta/cut_physical": ArraySpec("float64", 1),
        "meta/initial_cut_geometric": ArraySpec("float64", 1),
        "meta/collisions": ArraySpec("int64", 1),
        "meta/energy_total": ArraySpec("float64", 1),
        "meta/energy_max": ArraySpec("float64", 1),
        "meta/lr": ArraySpec("float64", 1),  # learning rate that succeeded (halved on retries)
        "history/loss": ArraySpec("float64", 3),  # (n, iters, K) every loss term per iteration
        "history/tail_actions": ArraySpec("float64", 4),  # (n, tail, T, 2) last iterations' actions
        "history/tail_starts": ArraySpec("float64", 3),  # (n, tail, 3)
    },
    attrs=("terms", "failures", "scene"),
    regenerate="roboninja optimize-demos",
    description="optimized expert cutting trajectories, one per train core",
)

POLICY_DATA = Schema(
    kind="policy-data",
    version=1,
    arrays={
        # one training tuple per row; images are rendered from these at training time
        "data/core_index": ArraySpec("int64", 1),  # (N,) index into the parent cores dataset
        "data/demo": ArraySpec("int64", 1),  # (N,) episode of the parent demos dataset
        "data/step": ArraySpec("int64", 1),  # (N,) step t of that demo
        "data/iteration": ArraySpec("int64", 1),  # (N,) optimizer iteration the path came from
        "data/tolerance": ArraySpec("float64", 1),  # (N,) τ, scene units
        "data/pose": ArraySpec("float64", 2),  # (N, 3) s*: the (perturbed) current pose
        "data/action": ArraySpec("float64", 2),  # (N, 2) label (θ_k, θ_v) taking s* to the next pose
        "data/next_pose": ArraySpec("float64", 2),  # (N, 3) ŝ_{t+1}: the shifted expert pose
    },
    attrs=("kind", "augmentation", "scene", "image"),
    regenerate="roboninja augment-tolerance",
    description="tolerance-augmented (τ, s*, a, ŝ) tuples for training a cutting policy",
)

# Models: one array per tensor under weights/ (names as in the network's state_dict), the
# architecture in attributes. Which tensors exist depends on the architecture, so the reader
# checks them against attrs["tensors"] when it rebuilds the network.
ESTIMATOR = Schema(
    kind="estimator",
    version=1,
    arrays={
        "history/train_loss": ArraySpec("float64", 1),  # (epochs,)
        "prior/p_core": ArraySpec("float32", 2),  # (R, R) mean train mask: the estimate with no contact
    },
    attrs=("architecture", "tensors", "training", "image", "metrics", "extra_cores"),
    regenerate="roboninja train-estimator",
    description="U-Net state estimator: collision map → core mask",
)

POLICY = Schema(
    kind="policy",
    version=1,
    arrays={"history/train_loss": ArraySpec("float64", 1), "history/val_loss": ArraySpec("float64", 1)},
    attrs=("architecture", "tensors", "training", "image", "scene", "kind", "validation"),
    regenerate="roboninja train-policy",
    description="cutting policy: [distance, knife, tolerance] images → (θ_k, θ_v)",
)

EVALUATION = Schema(
    kind="evaluation",
    version=2,
    older=(1,),
    arrays={
        # one episode per (method, core), ReplayBuffer layout: one row per executed move
        "data/pose": ArraySpec("float64", 2),  # (N, 3) the pose each move reached, retractions included
        # (N, 2) the action (θ_k, θ_v) that reached it: step(previous pose, action) = pose, the
        # previous pose of an episode's first row being the scene's start; the method's on
        # forward moves, the executor's retraction (|θ_v| > π/2) where data/move is 1; never NaN
        "data/action": ArraySpec("float64", 2, since=2),
        "data/move": ArraySpec("int8", 1),  # (N,) 0 forward, 1 retract
        "data/collision": ArraySpec("bool", 1),  # (N,) the blade met the core on this move
        "data/contact": ArraySpec("float64", 2),  # (N, 2) where (NaN on moves without collision)
        "data/energy": ArraySpec("float64", 1),  # (N,) NaN where the env has no energy
        "data/tolerance": ArraySpec("float64", 1),  # (N,) τ the move was chosen with (NaN: retraction)
        "meta/episode_ends": ArraySpec("int64", 1),
        "meta/core_index": ArraySpec("int64", 1),  # index into the parent cores dataset
        "meta/split": ArraySpec("int8", 1),  # index into attrs["splits"]
        "meta/method": ArraySpec("int8", 1),  # index into attrs["methods"]
        "meta/outcome": ArraySpec("int8", 1),  # index into attrs["outcomes"]
        "meta/stop": ArraySpec("int64", 1),  # moves the metrics count (a failing move excluded)
        "meta/metrics": ArraySpec("float64", 2),  # (n, K) per episode, names in attrs["metric_names"]
        # the estimated core mask before the first move and after each collision
        "estimate/mask": ArraySpec("bool", 3),  # (E, R, R)
        "estimate/episode": ArraySpec("int64", 1),  # (E,) episode it belongs to
        "estimate/move": ArraySpec("int64", 1),  # (E,) index within its episode of the move after
        # which it was made (-1: before the first move)
    },
    attrs=("methods", "outcomes", "splits", "metric_names", "env", "table", "image", "scene", "settings"),
    regenerate="roboninja evaluate",
    description="closed-loop cutting episodes of each method on each core, and Table I",
)

RUNS = Schema(
    kind="runs",
    version=2,
    older=(1,),
    arrays={
        # one episode per cut (core × cut angle), ReplayBuffer layout: one row per executed move
        "data/pose": ArraySpec("float64", 2),  # (N, 3) the scene pose the executor asked for
        "data/action": ArraySpec("float64", 2, since=2),  # (N, 2) the action that asked for it, as evaluation
        "data/commanded": ArraySpec("float64", 2),  # (N, 6) the robot pose sent (x, y, z m; rotation vector)
        "data/measured": ArraySpec("float64", 2),  # (N, 6) the measured TCP pose when the move ended
        "data/status": ArraySpec("int8", 1),  # (N,) index into attrs["statuses"]
        "data/t_start": ArraySpec("float64", 1),  # (N,) unix time the move was sent
        "data/t_end": ArraySpec("float64", 1),
        "data/move": ArraySpec("int8", 1),  # (N,) 0 forward, 1 retract
        "data/collision": ArraySpec("bool", 1),  # (N,) the sensor fired on this move
        "data/contact": ArraySpec("float64", 2),  # (N, 2) the knife tip (scene units) where it stopped
        "data/energy": ArraySpec("float64", 1),  # (N,) the twin's mpm world only; NaN on hardware
        "data/tolerance": ArraySpec("float64", 1),  # (N,) τ the move was chosen with (NaN: retraction)
        "meta/episode_ends": ArraySpec("int64", 1),
        "meta/core_index": ArraySpec("int64", 1),  # index into the parent cores (-1: an unknown object)
        "meta/angle": ArraySpec("float64", 1),  # the cut's rotation about the vertical axis, degrees
        "meta/outcome": ArraySpec("int8", 1),  # index into attrs["outcomes"]
        "meta/stop": ArraySpec("int64", 1),  # moves the metrics count
        "meta/metrics": ArraySpec("float64", 2),  # (n, K) names in attrs["metric_names"]
        "estimate/mask": ArraySpec("bool", 3),  # (E, R, R) before the first move and after each collision
        "estimate/episode": ArraySpec("int64", 1),
        "estimate/move": ArraySpec("int64", 1),
        # every load-cell sample the controller received, all cuts concatenated
        "sensor/t_recv": ArraySpec("float64", 1),
        "sensor/seq": ArraySpec("int64", 1),
        "sensor/t_sent": ArraySpec("float64", 1),
        "sensor/raw": ArraySpec("int64", 1),  # ADC counts
        "sensor/value": ArraySpec("float64", 1),  # tared and filtered (counts, or N when calibrated)
        "sensor/armed": ArraySpec("bool", 1),
        "sensor/collision": ArraySpec("bool", 1),  # this sample fired a collision
        "meta/sensor_ends": ArraySpec("int64", 1),
        # every control tick: the servo target, the measured TCP pose, the period (jitter)
        "tick/t": ArraySpec("float64", 1),
        "tick/commanded": ArraySpec("float64", 2),
        "tick/measured": ArraySpec("float64", 2),
        "tick/period": ArraySpec("float64", 1),
        "meta/tick_ends": ArraySpec("int64", 1),
    },
    attrs=(
        "robot",
        "method",
        "outcomes",
        "statuses",
        "metric_names",
        "stop_reasons",
        "events",
        "summary",
        "image",
        "scene",
        "config",
    ),
    regenerate="roboninja deploy",
    description="cuts made by a robot or its digital twin: every move, sensor sample and control tick",
)

SCHEMAS: dict[str, Schema] = {
    s.kind: s for s in (CORES, DEMOS, POLICY_DATA, ESTIMATOR, POLICY, EVALUATION, RUNS)
}


def schema_for(kind: str) -> Schema:
    """The current schema of `kind`, or a SchemaError listing the known kinds."""
    try:
        return SCHEMAS[kind]
    except KeyError:
        raise SchemaError(f"unknown dataset kind {kind!r}; known kinds: {', '.join(SCHEMAS)}") from None


def validate_group(group: zarr.Group, kind: str, where: str, *, committed: bool = True) -> Schema:
    """Check `group` against the schema of `kind`; raise SchemaError naming the first problem."""
    schema = schema_for(kind)
    attrs = dict(group.attrs)
    if committed:
        tag = attrs.get("schema")
        if not isinstance(tag, dict) or not str(tag.get("name", "")).startswith(SCHEMA_PREFIX):
            raise SchemaError(f"{where}: foreign zarr, not a roboninja dataset (no 'schema' attribute)")
        if tag.get("name") != schema.name:
            raise SchemaError(f"{where}: holds a {tag.get('name')!r} dataset, expected {schema.name!r}")
        found = tag.get("version")
        if found != schema.version and found not in schema.older:
            age = "older" if isinstance(found, int) and found < schema.version else "different"
            reads = ", ".join(f"{schema.kind}/{v}" for v in (*schema.older, schema.version))
            raise SchemaError(
                f"{where}: written with {age} schema {schema.kind}/{found}, this roboninja reads "
                f"{reads}; regenerate it with `{schema.regenerate}`"
            )
        missing = [key for key in COMMON_ATTRS + schema.attrs if key not in attrs]
    else:
        found = schema.version
        missing = [key for key in schema.attrs if key not in attrs]
    if missing:
        raise SchemaError(f"{where}: missing attribute(s) {', '.join(missing)}")
    for path, spec in schema.arrays.items():
        if spec.since > found:
            continue
        try:
            node = group[path]
        except KeyError:
            raise SchemaError(f"{where}: missing array '{path}'") from None
        if not isinstance(node, zarr.Array):
            raise SchemaError(f"{where}: '{path}' is a group, expected an array")
        if np.dtype(node.dtype) != np.dtype(spec.dtype) or node.ndim != spec.ndim:
            raise SchemaError(
                f"{where}: array '{path}' is {node.dtype} with {node.ndim} dims, "
                f"expected {spec.dtype} with {spec.ndim}"
            )
    return schema
