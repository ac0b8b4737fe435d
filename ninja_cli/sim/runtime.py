"""Taichi runtime setup, done when a simulator is built and never at import.

Taichi prints a banner and "Starting on arch" to stdout, which would corrupt `--json`
output; both are silenced or sent to stderr. Kernels compile into a persistent offline cache
in a known folder, so a second run of the same preset starts in seconds.
"""

from __future__ import annotations

import contextlib
import os
import sys
from pathlib import Path
from typing import Any

from ninja_cli.errors import NinjaError

_generation = 0
_settings: tuple[str, str] | None = None


def cache_dir() -> Path:
    base = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache"))
    return base / "roboninja" / "taichi"


def import_taichi() -> Any:
    os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "False")
    os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")  # otherwise ti.init tries the network
    import taichi as ti

    return ti


def ensure(arch: str, precision: str) -> Any:
    """Make Taichi run with (arch, precision); returns the `taichi` module.

    With the same settings the live runtime is reused, so several simulators coexist. Other
    settings need `ti.init`, which frees every field: a simulator built earlier becomes
    unusable, checks `generation()` before each call, and says so instead of crashing.
    """
    global _generation, _settings
    ti = import_taichi()
    if _settings == (arch, precision):
        return ti  # new fields can be added to a live runtime; earlier simulators stay valid
    check_arch(arch)
    with contextlib.redirect_stdout(sys.stderr):
        ti.init(
            arch=ti.cuda if arch == "cuda" else ti.cpu,
            default_fp=ti.f64 if precision == "f64" else ti.f32,
            offline_cache=True,
            offline_cache_file_path=str(cache_dir()),
            log_level=ti.WARN,
        )
    _generation += 1
    _settings = (arch, precision)
    return ti


def check_arch(arch: str) -> None:
    """Refuse CUDA where there is none (Taichi would quietly fall back to the CPU)."""
    if arch == "cuda":
        ti = import_taichi()
        with contextlib.redirect_stdout(sys.stderr):
            if not ti.lang.misc.is_arch_supported(ti.cuda):
                raise NinjaError("CUDA was requested but no CUDA device is available here; use --arch cpu")


def generation() -> int:
    return _generation
