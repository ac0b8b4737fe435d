"""Optional TensorBoard event files of the training curves (`--tensorboard DIR`).

Local files only, no cloud logging (the original required wandb, original §12 #22).
TensorBoard is an optional extra, so the package does not need it to train.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from pathlib import Path

from ninja_cli.errors import NinjaError

EpochLog = Callable[[int, dict[str, float]], None]  # (epoch, {"train": …, "val": …})


@contextlib.contextmanager
def epoch_log(folder: Path | None, run: str) -> Iterator[EpochLog]:
    """Yield `log(epoch, losses)` writing scalars under `folder/run`; a no-op without a folder."""
    if folder is None:
        yield lambda _epoch, _losses: None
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
        yield lambda epoch, losses: [writer.add_scalar(f"loss/{k}", v, epoch) for k, v in losses.items()]
    finally:
        writer.close()
