"""Methods, environments and the models they run on, built the same way by `evaluate` and
`deploy`: resolved from the store in the driver, rebuilt from plain payloads in the workers."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from ninja_cli.config import SceneConfig
from ninja_cli.datasets.coreset import CoreSet
from ninja_cli.datasets.demos import DemoSet
from ninja_cli.datasets.models import check_same_resolution, image_of, network_from_payload, network_payload
from ninja_cli.errors import NinjaError
from ninja_cli.learning.nets.precision import Precision
from ninja_cli.sim.config import SimConfig
from ninja_cli.store import Dataset, Store
from ninja_cli.store.refs import Ref

METHODS = ("roboninja", "non_adaptive", "greedy", "nn", "rl")
POLICY_KINDS = {"roboninja": "adaptive", "non_adaptive": "non_adaptive", "rl": "rl"}


@dataclass
class Models:
    """What the methods run on, resolved from the store."""

    estimator: Dataset
    policies: dict[str, Dataset]  # method → policy version (learned methods only)
    nn_cores: CoreSet | None = None
    nn_demos: DemoSet | None = None

    def key(self, method: str) -> str:
        """Which model version a method's episodes depend on (part names carry it)."""
        if method in self.policies:
            return self.policies[method].content_hash[:12]
        if method == "nn" and self.nn_demos is not None:
            return self.nn_demos.dataset.content_hash[:12]
        return "none"


def ancestor(store: Store, ds: Dataset, kind: str) -> Dataset | None:
    """The nearest recorded ancestor of `ds` of `kind`, if it is still in the store."""
    for parent in ds.attrs["parents"]:
        try:
            found = store.open(Ref(parent["kind"], version=parent["version"]))
        except NinjaError:
            continue
        if found.kind == kind:
            return found
        deeper = ancestor(store, found, kind)
        if deeper is not None:
            return deeper
    return None


def latest_policy(store: Store, kind: str) -> Dataset | None:
    return store.newest("policy", kind=kind)


def resolve_models(
    store: Store,
    methods: list[str],
    estimator_ref: str,
    policy_ref: str | None,
    image_of_cores,
    given: Mapping[str, Dataset] | None = None,
) -> Models:
    """Open every model the methods need; one-line errors for missing or mismatched ones.
    `given`: method → a policy to use instead of looking one up (a version not yet published,
    `commit.writer`'s `before_publish`)."""
    if policy_ref and "roboninja" not in methods:
        raise NinjaError(
            f"--policy {policy_ref} is the roboninja method's policy, and --methods has no roboninja "
            "(the baselines take the newest policy of their kind)"
        )
    estimator = store.open(estimator_ref, expect_kind="estimator")
    est_image = image_of(estimator.attrs)
    check_same_resolution(est_image, image_of_cores, estimator.ref, "the cores")
    policies: dict[str, Dataset] = {}
    for method in methods:
        if method not in POLICY_KINDS:
            continue
        kind = POLICY_KINDS[method]
        if given and method in given:
            ds = given[method]
            if ds.attrs.get("kind") != kind:
                raise NinjaError(f"{ds.ref} is a {ds.attrs.get('kind')} policy; {method} needs a {kind} one")
        elif method == "roboninja" and policy_ref:
            ds = store.open(policy_ref, expect_kind="policy")
            if ds.attrs.get("kind") != "adaptive":
                raise NinjaError(
                    f"{ds.ref} is a {ds.attrs.get('kind')} policy; --policy takes an adaptive one"
                )
        else:
            ds = latest_policy(store, kind)
            if ds is None:
                how = "roboninja train-policy --kind rl" if kind == "rl" else "roboninja train"
                raise NinjaError(
                    f"method {method} needs a {kind} policy and the store has none; make one with `{how}`"
                )
        check_same_resolution(est_image, image_of(ds.attrs), estimator.ref, ds.ref)
        policies[method] = ds
    models = Models(estimator, policies)
    if "nn" in methods:
        source = (  # the demos of the policies evaluated beside it, else of the newest ones
            policies.get("roboninja")
            or policies.get("non_adaptive")
            or latest_policy(store, "adaptive")
            or latest_policy(store, "non_adaptive")
        )
        demos = ancestor(store, source, "demos") if source is not None else None
        if demos is None and store.versions("demos"):
            demos = store.open("demos@latest")
        if demos is None:
            raise NinjaError(
                "method nn retrieves expert demos and the store has none; make them with `roboninja train`"
            )
        cores = ancestor(store, demos, "cores")
        if cores is None:
            raise NinjaError(f"{demos.ref}: its cores version is gone from the store; nn needs their masks")
        models.nn_cores, models.nn_demos = CoreSet(store.verify(cores)), DemoSet(store.verify(demos))
        check_same_resolution(
            est_image, models.nn_cores.image, estimator.ref, f"the nn database ({cores.ref})"
        )
    return models


def method_payload(method: str, models: Models) -> dict[str, Any]:
    """Everything a worker needs to rebuild a method, as plain arrays (no store access there)."""
    if method in models.policies:
        return {"network": network_payload(models.policies[method])}
    if method == "nn":
        assert models.nn_cores is not None and models.nn_demos is not None
        from ninja_cli.evaluation.methods.nn import database_arrays

        return database_arrays(models.nn_cores, models.nn_demos)
    return {}


_CACHE: dict[tuple, Any] = {}


def cached(key: tuple, make: Callable[[], Any]) -> Any:
    """Per-process reuse of envs, estimators and methods across the jobs a worker runs."""
    if key not in _CACHE:
        _CACHE[key] = make()
    return _CACHE[key]


def build_method(
    method: str,
    payload: dict[str, Any],
    key: str,
    image,
    scene: SceneConfig,
    precision: Precision = Precision.fp32,
) -> Any:
    """`precision` is the learned policies' inference format (already resolved: workers never measure)."""

    def make() -> Any:
        if method in ("roboninja", "non_adaptive"):
            from ninja_cli.evaluation.methods.learned import PolicyMethod
            from ninja_cli.learning.policy_learning import CuttingPolicy

            policy = CuttingPolicy(
                network_from_payload(payload["network"]), image, scene, precision=precision
            )
            return PolicyMethod(policy, method, adaptive=method == "roboninja")
        if method == "rl":
            from ninja_cli.evaluation.methods.rl import RLMethod

            return RLMethod.from_payload(payload["network"], image, scene)
        if method == "greedy":
            from ninja_cli.evaluation.methods.greedy import GreedyMethod

            return GreedyMethod(image, scene)
        from ninja_cli.evaluation.methods.nn import NNMethod

        return NNMethod.from_arrays(payload, scene)

    return cached(("method", method, key, precision), make)


def build_env(
    env: str, sim: SimConfig | None, batch: int, scene: SceneConfig, collision: str = "blade"
) -> Any:
    if env == "geometric":
        from ninja_cli.evaluation.envs.geometric import GeometricEnv

        return GeometricEnv(scene, collision)
    from ninja_cli.evaluation.envs.mpm import MpmEnv

    assert sim is not None
    config = dataclasses.replace(sim, batch=batch)
    return cached(
        ("env", repr(config), collision), lambda: MpmEnv(scene, config, collision, shared_simulator)
    )


def shared_simulator(config: SimConfig) -> Any:
    """One simulator per grid and process, whatever the collision rule of the env asking: a
    second build would compile the same kernels again (~5 s a worker)."""
    from ninja_cli.sim.simulator import CuttingSim

    key = ("simulator", repr(config))
    if key in _CACHE and not _CACHE[key].alive:  # Taichi was re-initialised since
        del _CACHE[key]
    return cached(key, lambda: CuttingSim(config))
