"""One training loop for both networks: seeded batches, bf16 where it pays, a checkpoint every epoch.

Batches are synthesized in memory by the caller's `make_batch(generator, size)`; the generator
is re-seeded from (seed, epoch) at the start of every epoch, so an epoch's batches depend on
nothing but the seed and its number. With the model and optimizer state saved after each
epoch, a killed run resumed from its last checkpoint computes what an uninterrupted run would
have, bit for bit on the same machine. Checkpoints are plain tensors (`torch.load(...,
weights_only=True)` reads them without unpickling code), written to a temporary file and renamed.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import nn

from ninja_cli.config import ImageConfig
from ninja_cli.errors import ConfigError, InputFileError
from ninja_cli.learning.nets.precision import Precision, resolve

Inputs = torch.Tensor | tuple[torch.Tensor, ...]  # a network's positional inputs
BatchFn = Callable[[torch.Generator, int], tuple[Inputs, torch.Tensor]]
LossFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
EpochCallback = Callable[[int, int, dict[str, float]], None]  # (epoch done, epochs, last losses)


LR_SCHEDULES = ("constant", "cosine")


@dataclass(frozen=True)
class TrainConfig:
    epochs: int = 20
    steps_per_epoch: int = 100
    batch_size: int = 32
    lr: float = 1e-4  # the paper's Adam
    weight_decay: float = 1e-6
    lr_schedule: str = "constant"  # or "cosine": lr → 0 over all steps (LR_SCHEDULES)
    seed: int = 0
    precision: str = Precision.auto.value  # fp32, bf16 (autocast; the loss stays float32) or auto
    channels_last: bool = True

    def __post_init__(self) -> None:
        if self.precision not in {p.value for p in Precision}:
            raise ValueError(f"precision must be auto, fp32 or bf16, got {self.precision!r}")
        if self.epochs < 1 or self.steps_per_epoch < 1 or self.batch_size < 2:
            raise ValueError("epochs and steps per epoch must be ≥ 1 and the batch ≥ 2 (batch norm)")
        if not 0 < self.lr <= 1 or self.weight_decay < 0:
            raise ValueError(f"lr must be in (0, 1] and weight decay ≥ 0, got {self.lr}, {self.weight_decay}")
        if self.lr_schedule not in LR_SCHEDULES:
            raise ValueError(
                f"lr schedule must be one of {', '.join(LR_SCHEDULES)}, got {self.lr_schedule!r}"
            )

    def lr_at(self, step: int) -> float:
        """The learning rate of global step `step` (0-based): a function of the step alone, so a
        resumed training continues the same schedule."""
        if self.lr_schedule == "constant":
            return self.lr
        total = self.epochs * self.steps_per_epoch
        return 0.5 * self.lr * (1.0 + math.cos(math.pi * step / total))


def resolve_device(name: str) -> torch.device:
    """`auto` → CUDA when present, else the CPU; `cuda` without a GPU is a user error."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise ConfigError("--device cuda: no CUDA device is available here (use --device cpu or auto)")
    if name not in ("cpu", "cuda"):
        raise ConfigError(f"--device must be auto, cpu or cuda, got {name!r}")
    return torch.device(name)


def autocast(device: torch.device, enabled: bool) -> contextlib.AbstractContextManager:
    """bf16 autocast on either device, when `enabled` (see `nets.precision` for when it pays)."""
    return torch.autocast(device.type, dtype=torch.bfloat16, enabled=enabled)


def resolved(config: TrainConfig, device: torch.device) -> TrainConfig:
    """`config` with `auto` precision replaced by this machine's choice: the format changes the
    weights, so a stage records the resolved one in its parameters."""
    return dataclasses.replace(config, precision=resolve(config.precision, device).value)


def to_device(x: Inputs, device: torch.device, memory: torch.memory_format) -> tuple[torch.Tensor, ...]:
    """Inputs as a tuple on `device`, images (4-D) in the memory format the network was put in."""
    parts = x if isinstance(x, tuple) else (x,)
    return tuple(
        t.to(device, non_blocking=True).contiguous(memory_format=memory) if t.dim() == 4 else t.to(device)
        for t in parts
    )


def bf16_pays_off(image: ImageConfig, batch: int = 1) -> bool:
    """Whether policy inference in bf16 should autocast this call. Measured on a CPU with bf16
    units: at 256 px bf16 takes 8 ms against 12 (batch 1); at 64 px the network is so small that
    at batch 1 autocast's per-op casts cost more than they save (6.9 against 4.6 ms, one thread),
    while a batch of 18 (closed-loop evaluation) takes 16.7 against 25.9 ms."""
    return image.resolution >= 128 or batch >= 4


def prepare(net: nn.Module, device: torch.device, channels_last: bool) -> nn.Module:
    net = net.to(device)
    return net.to(memory_format=torch.channels_last) if channels_last else net


@dataclass
class History:
    train_loss: list[float] = field(default_factory=list)  # mean over each epoch
    val_loss: list[float] = field(default_factory=list)  # after each epoch, if validated
    seconds: list[float] = field(default_factory=list)  # wall time of each epoch
    resumed_from_epoch: int = 0  # epochs that came from a checkpoint of an interrupted run

    def as_dict(self) -> dict[str, list[float]]:
        return {"train_loss": self.train_loss, "val_loss": self.val_loss, "seconds": self.seconds}


def epoch_generator(seed: int, epoch: int, device: torch.device) -> torch.Generator:
    g = torch.Generator(device="cpu")
    g.manual_seed(seed * 1_000_003 + epoch)
    return g


def _unusable(checkpoint: Path, why: str) -> InputFileError:
    return InputFileError(
        f"cannot resume from {checkpoint}: {why}; rerun with --no-resume to start over (or delete the file)"
    )


def load_checkpoint(checkpoint: Path, device: torch.device) -> dict:
    """A training checkpoint's tensors, or one line naming the file and `--no-resume`: a run
    killed while the disk filled, or a copied half file, must not end in torch's traceback."""
    try:
        state = torch.load(checkpoint, map_location=device, weights_only=True)
    except Exception as e:  # torch raises RuntimeError, EOFError, UnpicklingError, … for a bad file
        raise _unusable(checkpoint, f"not a readable checkpoint ({type(e).__name__})") from None
    if not isinstance(state, dict):
        raise _unusable(checkpoint, "not a training checkpoint")
    return state


def save_checkpoint(path: Path, state: dict) -> None:
    """Write `state` (tensors and plain values) atomically: a kill leaves the old checkpoint or the new."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    torch.save(state, tmp)
    with tmp.open("rb") as f:
        os.fsync(f.fileno())
    os.replace(tmp, path)


def fit(
    net: nn.Module,
    config: TrainConfig,
    make_batch: BatchFn,
    loss_fn: LossFn,
    *,
    device: torch.device,
    checkpoint: Path | None = None,
    validate: Callable[[nn.Module], float] | None = None,
    on_epoch: EpochCallback | None = None,
    on_step: Callable[[int, int], None] | None = None,
) -> History:
    """Train `net` in place for `config.epochs`, resuming from `checkpoint` if it holds one."""
    net = prepare(net, device, config.channels_last)
    bf16 = resolve(config.precision, device) is Precision.bf16
    optim = torch.optim.Adam(net.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    history = History()
    start = 0
    if checkpoint is not None and checkpoint.is_file():
        state = load_checkpoint(checkpoint, device)
        try:
            net.load_state_dict(state["model"])
            optim.load_state_dict(state["optim"])
            start = int(state["epoch"])
            history = History(**state["history"], resumed_from_epoch=start)
        except (KeyError, TypeError, ValueError, RuntimeError) as e:
            raise _unusable(checkpoint, f"it does not fit this network ({type(e).__name__})") from None
    memory = torch.channels_last if config.channels_last else torch.contiguous_format
    for epoch in range(start, config.epochs):
        t0 = time.perf_counter()
        net.train()
        generator = epoch_generator(config.seed, epoch, device)
        total = 0.0
        for step in range(config.steps_per_epoch):
            x, y = make_batch(generator, config.batch_size)
            inputs = to_device(x, device, memory)
            y = y.to(device, non_blocking=True)
            if config.lr_schedule != "constant":
                for group in optim.param_groups:
                    group["lr"] = config.lr_at(epoch * config.steps_per_epoch + step)
            with autocast(device, bf16):
                prediction = net(*inputs)
            loss = loss_fn(prediction.float(), y)
            optim.zero_grad(set_to_none=True)
            loss.backward()
            optim.step()
            total += float(loss.detach())
            if on_step:
                on_step(epoch * config.steps_per_epoch + step + 1, config.epochs * config.steps_per_epoch)
        history.train_loss.append(total / config.steps_per_epoch)
        if validate is not None:
            net.eval()
            with torch.no_grad():
                history.val_loss.append(float(validate(net)))
        history.seconds.append(time.perf_counter() - t0)
        if checkpoint is not None:
            save_checkpoint(
                checkpoint,
                {
                    "epoch": epoch + 1,
                    "model": net.state_dict(),
                    "optim": optim.state_dict(),
                    "history": history.as_dict(),
                },
            )
        if on_epoch:
            losses = {"train": history.train_loss[-1]}
            if history.val_loss:
                losses["val"] = history.val_loss[-1]
            on_epoch(epoch + 1, config.epochs, losses)
    net.eval()
    return history
