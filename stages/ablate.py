"""Stage evaluate --ablate: RoboNinja with one closed-loop parameter swept over the paper's range
(Fig. 10), every point an evaluation that resumes like one and commits nothing."""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass

from ninja_cli.errors import NinjaError
from ninja_cli.evaluation.closed_loop import LoopConfig
from ninja_cli.store import Store
from stages.evaluate import EvaluationRequest, Progress, RunSettings, run

ABLATIONS: dict[str, tuple[str, tuple[float, ...]]] = {
    "threshold": ("threshold", (0.15, 0.2, 0.25, 0.3, 0.4, 0.5)),
    "tolerance-increment": ("tolerance_increment", (0.0, 0.0025, 0.005, 0.01, 0.015, 0.02)),
    "retract-steps": ("retract_steps", (4, 6, 8, 10, 14, 18)),
}


@dataclass
class AblationSummary:
    parameter: str
    values: list[float]
    env: str
    splits: list[str]
    results: list[dict[str, dict[str, float]]]  # per value: split → Table I cells of RoboNinja
    default: float  # the paper's value of the parameter (LoopConfig's default)
    seconds: float = 0.0


def ablate(
    store: Store,
    parameter: str,
    request: EvaluationRequest,
    settings: RunSettings,
    *,
    on_step: Progress | None = None,
) -> AblationSummary:
    """RoboNinja with one loop parameter swept over the paper's range (Fig. 10); everything else
    as `request` has it (its methods are ignored). Each point resumes like a plain evaluation;
    nothing is committed."""
    if parameter not in ABLATIONS:
        raise NinjaError(f"unknown ablation {parameter!r}; choose from {', '.join(ABLATIONS)}")
    t0 = time.perf_counter()
    field_name, values = ABLATIONS[parameter]
    results = []
    for k, value in enumerate(values):
        if on_step:
            on_step(f"ablate {parameter}", k, len(values), f"{value:g}")
        cast = int(value) if field_name == "retract_steps" else float(value)
        point = dataclasses.replace(
            request, methods=["roboninja"], loop=dataclasses.replace(request.loop, **{field_name: cast})
        )
        summary = run(store, point, settings, on_step=on_step, commit=False)
        results.append(summary.table["roboninja"])
    if on_step:
        on_step(f"ablate {parameter}", len(values), len(values))
    default = float(getattr(LoopConfig(), field_name))
    return AblationSummary(
        parameter,
        [float(v) for v in values],
        request.env,
        request.splits,
        results,
        default,
        time.perf_counter() - t0,
    )
