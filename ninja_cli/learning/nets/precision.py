"""Which float format the networks compute in: bf16 autocast only where this machine pays it back.

bf16 autocast made training ~2–3× faster on a CPU with bf16 units (AVX512-BF16, AMX), and 38.6×
*slower* on one without (an AMD EPYC with AVX2 only: one conv layer, batch 32, 64 channels, 64²,
forward + backward, 774 ms in float32 against 29 888 ms), because oneDNN then emulates every bf16
operation. So `auto`, the default everywhere, decides per machine:

- CUDA: bf16 where the GPU supports it (`torch.cuda.is_bf16_supported`).
- A CPU whose flags are known and name no bf16 unit: float32, with nothing to measure (emulation
  is certain).
- Otherwise (bf16 units, or flags unknown as on macOS): a one-off micro-benchmark of one conv layer
  in both formats; bf16 only if it is clearly faster. The verdict is cached per machine (CPU model,
  flags, torch version, threads) in the user's cache directory, so a later process decides at once.

A stage resolves `auto` before it trains and records the resolved format in its parameters (it
changes the weights); evaluation and deploy record what their inference used.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import platform
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import torch

from ninja_cli.config import Precision

BF16_FLAGS = ("avx512_bf16", "amx_bf16", "bf16", "svebf16")  # x86 and aarch64 /proc/cpuinfo names
BF16_MIN_SPEEDUP = 1.2  # below this a measured gain is noise, and float32 is the exact choice


@dataclass(frozen=True)
class CpuInfo:
    """What timings are reported beside: the CPU model and torch's vector capability."""

    model: str
    capability: str  # torch.backends.cpu.get_cpu_capability(): AVX2, AVX512, …
    flags: tuple[str, ...] | None  # None where the OS does not tell (no /proc/cpuinfo)

    @property
    def bf16_units(self) -> bool | None:
        """True/False from the flags; None when the flags are unknown."""
        if self.flags is None:
            return None
        return any(f in self.flags for f in BF16_FLAGS)

    def describe(self) -> str:
        units = {True: "bf16 units", False: "no bf16 units", None: "bf16 units unknown"}[self.bf16_units]
        return f"{self.model} ({self.capability}, {units})"

    def as_params(self) -> dict:
        return {k: v for k, v in asdict(self).items() if k != "flags"} | {"bf16_units": self.bf16_units}


@functools.cache
def cpu_info() -> CpuInfo:
    model, flags = "", None
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        text = ""
    for line in text.splitlines():
        key, _, value = line.partition(":")
        key = key.strip().lower()
        if key == "model name" and not model:
            model = value.strip()
        elif key in ("flags", "features") and flags is None:
            flags = tuple(value.split())
    model = model or platform.processor() or platform.machine() or "unknown CPU"
    return CpuInfo(model, torch.backends.cpu.get_cpu_capability(), flags)


def _cache_file() -> Path:
    root = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return root / "roboninja" / "precision.json"


def _machine_key(info: CpuInfo) -> str:
    text = json.dumps([info.model, info.flags, torch.__version__, torch.get_num_threads()])
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def measure_bf16_speedup(repeats: int = 3) -> float:
    """float32 time / bf16-autocast time of one conv layer, forward + backward (the networks'
    dominant operation), best of `repeats`. About a second where bf16 is emulated."""
    generator = torch.Generator().manual_seed(0)
    conv = torch.nn.Conv2d(32, 32, 3, padding=1).to(memory_format=torch.channels_last)
    x = torch.randn(16, 32, 32, 32, generator=generator).contiguous(memory_format=torch.channels_last)

    def once(bf16: bool) -> float:
        t0 = time.perf_counter()
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            y = conv(x)
        y.float().square().mean().backward()
        return time.perf_counter() - t0

    once(False), once(True)  # warm-up: oneDNN builds its kernels on the first call
    fp32 = min(once(False) for _ in range(repeats))
    bf16 = min(once(True) for _ in range(repeats))
    return fp32 / bf16


def _cpu_bf16_pays_off() -> bool:
    info = cpu_info()
    if info.bf16_units is False:
        return False
    key, path = _machine_key(info), _cache_file()
    try:
        cached = json.loads(path.read_text())
    except (OSError, ValueError):
        cached = {}
    if not isinstance(cached, dict):
        cached = {}
    if isinstance(cached.get(key), dict) and "speedup" in cached[key]:
        return float(cached[key]["speedup"]) >= BF16_MIN_SPEEDUP
    speedup = measure_bf16_speedup()
    cached[key] = {"speedup": speedup, "cpu": info.describe(), "torch": torch.__version__}
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        tmp.write_text(json.dumps(cached, indent=1))
        os.replace(tmp, path)
    except OSError:
        pass  # a read-only home only costs the next process the same second of measuring
    return speedup >= BF16_MIN_SPEEDUP


@functools.cache
def machine_precision(device_type: str) -> Precision:
    """What `auto` means on this machine for `device_type` ('cpu' or 'cuda')."""
    if device_type == "cuda":
        return Precision.bf16 if torch.cuda.is_bf16_supported() else Precision.fp32
    return Precision.bf16 if _cpu_bf16_pays_off() else Precision.fp32


def resolve(requested: Precision | str, device: torch.device | str = "cpu") -> Precision:
    """`auto` → this machine's choice; fp32 and bf16 stay as asked."""
    requested = Precision(requested)
    if requested is Precision.auto:
        return machine_precision(torch.device(device).type)
    return requested


def described(used: Precision, requested: Precision | str, device: torch.device | str) -> dict:
    """What a version records about its arithmetic: asked, used, and the hardware it ran on."""
    record = {
        "requested": Precision(requested).value,
        "used": used.value,
        "device": torch.device(device).type,
    }
    return record | {"cpu": cpu_info().as_params()}
