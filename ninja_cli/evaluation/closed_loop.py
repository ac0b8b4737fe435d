"""The closed loop of paper §III-C / §V-A, shared by every method and every environment.

Each step: the collision points found so far → estimator → core mask at S_thr → distance
image → method → next pose → environment. On a collision the contact point joins the
collision map, the knife retracts R_dis moves back along its own forward path (every one
executed and counted), and, for adaptive methods, the tolerance of the R_dis path steps from
where the retraction ends rises by τ+ and then decays linearly to 0 over `decay_steps`. Raises
accumulate over repeated collisions, clipped to the range the policy was trained for.

An episode ends when the tip reaches the board (complete), on the collision after
`max_collisions` (fail), on a move whose energy exceeds `energy_limit` (fail; that move is not
counted by the metrics, as in the paper), or after `max_moves` executed moves (fail,
"step_cap": the original had no cap, original §12 #18). Episodes of a batch run in lockstep,
one move each per step, so the method, the estimator and the environment see whole batches.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from ninja_cli import images, kinematics
from ninja_cli.config import ImageConfig, SceneConfig, check_core_threshold
from ninja_cli.evaluation.envs.base import Env
from ninja_cli.evaluation.methods.base import Method, Observation

FORWARD, RETRACT = 0, 1
OUTCOMES = ("complete", "collisions", "energy", "step_cap")

EstimateFn = Callable[[list[np.ndarray], float], np.ndarray]  # contact lists, S_thr → masks (B, R, R)


MAX_MOVES = 10_000  # 33x the original's cap: beyond it an episode is a hang, not a cut


@dataclass(frozen=True)
class LoopConfig:
    """The executor's parameters; defaults are the paper's (§V-A) and the original's limits."""

    threshold: float = images.CORE_THRESHOLD  # S_thr
    retract_steps: int = 8  # R_dis
    tolerance_increment: float = 0.005  # τ+
    decay_steps: int = 5  # τ falls back to 0 linearly over this many steps after the raise
    max_tolerance: float = images.TOLERANCE_RANGE
    max_collisions: int = 10
    energy_limit: float = 3.0
    max_moves: int = 300

    def __post_init__(self) -> None:
        check_core_threshold(self.threshold)
        if not 1 <= self.max_moves <= MAX_MOVES:
            raise ValueError(f"max_moves must be in [1, {MAX_MOVES}], got {self.max_moves}")
        for name in ("retract_steps", "decay_steps"):  # a retraction undoes moves already made
            if not 0 <= getattr(self, name) <= self.max_moves:
                raise ValueError(
                    f"{name} must be in [0, max_moves = {self.max_moves}], got {getattr(self, name)}"
                )
        if not 0.0 <= self.tolerance_increment <= self.max_tolerance:
            raise ValueError(f"tolerance_increment must be in [0, {self.max_tolerance}]")


def tolerance_raise(config: LoopConfig) -> np.ndarray:
    """The increments added to τ from the step where a retraction ends: R_dis × τ+, then the decay."""
    decay = [
        config.tolerance_increment * (config.decay_steps - 1 - j) / config.decay_steps
        for j in range(config.decay_steps)
    ]
    return np.array([config.tolerance_increment] * config.retract_steps + decay)


@dataclass
class Episode:
    """One executed episode, one row per move (see the `evaluation` schema)."""

    poses: np.ndarray  # (M, 3) the pose each move reached
    actions: np.ndarray  # (M, 2) the (θ_k, θ_v) each move executed: the method's, or a retraction's
    move: np.ndarray  # (M,) FORWARD or RETRACT
    collision: np.ndarray  # (M,) bool
    contact: np.ndarray  # (M, 2)
    energy: np.ndarray  # (M,)
    tolerance: np.ndarray  # (M,) NaN on retractions
    outcome: str
    stop: int  # how many moves the metrics count
    masks: np.ndarray  # (E, R, R) bool: the estimate before the first move and after each collision
    mask_moves: np.ndarray  # (E,) the move after which each estimate was made (-1: before any)


@dataclass
class _State:
    path: list[np.ndarray]
    tolerance: np.ndarray
    rows: dict[str, list] = field(
        default_factory=lambda: {k: [] for k in ("pose", "action", "move", "col", "contact", "energy", "tol")}
    )
    contacts: list[np.ndarray] = field(default_factory=list)
    retract_left: int = 0
    collisions: int = 0
    outcome: str = ""
    stop: int = -1
    masks: list[np.ndarray] = field(default_factory=list)
    mask_moves: list[int] = field(default_factory=list)

    def record(
        self,
        pose: np.ndarray,
        action: np.ndarray,
        move: int,
        collision: bool,
        contact: np.ndarray,
        energy: float,
        tol: float,
    ) -> None:
        values = (pose, action, move, collision, contact, energy, tol)
        for key, value in zip(self.rows, values, strict=True):
            self.rows[key].append(value)

    def episode(self) -> Episode:
        n = len(self.rows["move"])
        return Episode(
            np.array(self.rows["pose"], np.float64).reshape(n, 3),
            np.array(self.rows["action"], np.float64).reshape(n, 2),
            np.array(self.rows["move"], np.int8),
            np.array(self.rows["col"], bool),
            np.array(self.rows["contact"], np.float64).reshape(n, 2),
            np.array(self.rows["energy"], np.float64),
            np.array(self.rows["tol"], np.float64),
            self.outcome,
            n if self.stop < 0 else self.stop,
            np.stack(self.masks) if self.masks else np.zeros((0, 0, 0), bool),
            np.array(self.mask_moves, np.int64),
        )


class ClosedLoop:
    """One batch of episodes, stepped by `run()`; `episodes()` is readable at any moment, so a run
    stopped by the hardware (or by an exception in the method or the estimator) keeps every move
    it made."""

    def __init__(
        self,
        method: Method,
        env: Env,
        estimate: EstimateFn,
        contours: Sequence[np.ndarray],
        scene: SceneConfig,
        config: LoopConfig = LoopConfig(),
    ) -> None:
        self.method, self.env, self.estimate = method, env, estimate
        self.contours, self.scene, self.config = list(contours), scene, config
        self.states: list[_State] = []

    def run(self, on_move: Callable[[int, int], None] | None = None) -> list[Episode]:
        """Run every episode to its end; `on_move(moves, episodes_done)` after each step."""
        method, env, scene, config = self.method, self.env, self.scene, self.config
        n = len(self.contours)
        method.reset(n)
        bump = tolerance_raise(config)
        cap = config.max_moves + len(bump) + 2
        self.states = states = []
        start = env.reset(self.contours)
        states.extend(_State([start[b].copy()], np.zeros(cap)) for b in range(n))
        masks = self.estimate([np.zeros((0, 2))] * n, config.threshold)
        distance = torch.as_tensor(np.stack([images.distance_image(m) for m in masks]))
        for b, s in enumerate(states):
            s.masks.append(masks[b].copy())
            s.mask_moves.append(-1)
        active = np.ones(n, bool)
        moves = 0
        while active.any():
            forward = active & np.array([s.retract_left == 0 for s in states])
            current = np.stack([s.path[-1] for s in states])
            targets = current.copy()
            executed = np.zeros((n, 2))
            step = np.array([len(s.path) - 1 for s in states])
            tol = np.array([s.tolerance[len(s.path) - 1] if method.adaptive else 0.0 for s in states])
            rows = np.nonzero(forward)[0]
            if len(rows):
                obs = Observation(
                    episodes=rows,
                    poses=current[rows],
                    step=step[rows],
                    tolerance=tol[rows],
                    mask=masks[rows],
                    distance=distance[torch.as_tensor(rows)],
                    contacts=[np.array(states[b].contacts).reshape(-1, 2) for b in rows],
                )
                actions = np.asarray(method.act(obs), np.float64)
                targets[rows] = kinematics.step(current[rows], actions, scene.step_length)
                executed[rows] = actions
            for b in np.nonzero(active & ~forward)[0]:
                targets[b] = states[b].path[-2]
                # one step_length back up the path: an action in the same convention, |θ_v| > π/2
                executed[b] = kinematics.actions_from_poses(np.stack([current[b], targets[b]]))[0]
            result = env.move(targets, active, forward)
            moves += 1
            collided = []
            for b in np.nonzero(active)[0]:
                s = states[b]
                is_forward = bool(forward[b])
                hit = bool(result.collision[b]) and is_forward
                s.record(
                    targets[b],
                    executed[b],
                    FORWARD if is_forward else RETRACT,
                    hit,
                    result.contact[b],
                    float(result.energy[b]),
                    float(tol[b]) if is_forward else np.nan,
                )
                if is_forward:
                    s.path.append(targets[b].copy())
                else:
                    s.path.pop()
                    s.retract_left -= 1
                if result.energy[b] > config.energy_limit:
                    s.outcome, s.stop = "energy", len(s.rows["move"]) - 1
                elif hit:
                    s.collisions += 1
                    s.contacts.append(np.asarray(result.contact[b], np.float64))
                    if s.collisions > config.max_collisions:
                        s.outcome = "collisions"
                    else:
                        s.retract_left = min(config.retract_steps, len(s.path) - 1)
                        if method.adaptive:
                            at = len(s.path) - 1 - s.retract_left
                            s.tolerance[at : at + len(bump)] = np.clip(
                                s.tolerance[at : at + len(bump)] + bump, 0.0, config.max_tolerance
                            )
                        collided.append(b)
                elif is_forward and targets[b, 1] <= scene.meat_lower[1]:
                    s.outcome = "complete"
                if not s.outcome and len(s.rows["move"]) >= config.max_moves:
                    s.outcome = "step_cap"
                if s.outcome:
                    active[b] = False
            if collided:
                fresh = self.estimate([np.array(states[b].contacts) for b in collided], config.threshold)
                for b, m in zip(collided, fresh, strict=True):
                    masks[b] = m
                    distance[b] = torch.as_tensor(images.distance_image(m))
                    states[b].masks.append(m.copy())
                    states[b].mask_moves.append(len(states[b].rows["move"]) - 1)
            if on_move:
                on_move(moves, int((~active).sum()))
        return self.episodes()

    def episodes(self, unfinished: str = "") -> list[Episode]:
        """The episodes so far; one still running gets the outcome `unfinished` (e.g. "stopped")."""
        out = []
        for s in self.states:
            ep = s.episode()
            if not ep.outcome:
                ep.outcome = unfinished
            out.append(ep)
        return out


def run_episodes(
    method: Method,
    env: Env,
    estimate: EstimateFn,
    contours: Sequence[np.ndarray],
    scene: SceneConfig,
    config: LoopConfig = LoopConfig(),
    on_move: Callable[[int, int], None] | None = None,
) -> list[Episode]:
    """Run one episode per core contour, all in one batch; `on_move(moves, episodes_done)`."""
    return ClosedLoop(method, env, estimate, contours, scene, config).run(on_move)


def estimator_fn(estimator, image: ImageConfig) -> EstimateFn:
    """Batch an `estimation.Estimator` over episodes: one forward pass for all new collision maps."""

    def estimate(contacts: list[np.ndarray], threshold: float) -> np.ndarray:
        maps = torch.as_tensor(np.stack([images.collision_map(c, image) for c in contacts]))
        p = estimator.probability(maps).cpu().numpy()
        return np.asarray(images.core_from_probability(p, threshold))

    return estimate
