"""Optional TensorBoard event files of a training run (`--tensorboard DIR`).

Local files only, no cloud logging (the original required wandb, original §12 #22).
TensorBoard is an optional extra, so the package does not need it to train. A run's folder is
named `<stage>-<run id>`, and the committed version records that id (`attrs["run"]`), so a log
can be matched to the model it made.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from ninja_cli.errors import NinjaError
from ninja_cli.store.attrs import flatten


class TrainingLog:
    """Scalars per epoch, and at the end the hyper-parameters beside the final metrics (the
    HPARAMS tab compares runs); every call is a no-op when no folder was given."""

    def __init__(self, writer: Any | None, folder: Path | None) -> None:
        self.writer, self.folder = writer, folder

    def epoch(self, epoch: int, scalars: dict[str, float]) -> None:
        """`scalars` keyed by tag (`loss/train`, `loss/val`, `iou/val`)."""
        if self.writer is not None:
            for tag, value in scalars.items():
                self.writer.add_scalar(tag, value, epoch)

    def hparams(self, params: dict[str, Any], metrics: dict[str, Any]) -> None:
        """Nested `params` and `metrics` flattened to `a/b` keys; only numbers, strings and bools
        are kept, as TensorBoard's hparams plugin takes nothing else."""
        if self.writer is not None:
            kept = {k: v for k, v in flatten(params, "/").items() if isinstance(v, (bool, int, float, str))}
            scores = {f"final/{k}": float(v) for k, v in flatten(metrics, "/").items() if _number(v)}
            self.writer.add_hparams(kept, scores, run_name=".")


def _number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


@contextlib.contextmanager
def training_log(folder: Path | None, run: str) -> Iterator[TrainingLog]:
    """Yield a `TrainingLog` writing under `folder/run`, or one that writes nothing."""
    if folder is None:
        yield TrainingLog(None, None)
        return
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        raise NinjaError("--tensorboard needs TensorBoard: pip install 'roboninja[tensorboard]'") from None
    try:
        writer = SummaryWriter(str(folder / run))
    except OSError as e:
        raise NinjaError(f"--tensorboard {folder}: cannot write there ({e.strerror})") from None
    try:
        yield TrainingLog(writer, folder / run)
    finally:
        writer.close()
