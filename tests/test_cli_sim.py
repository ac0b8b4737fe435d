"""`roboninja sim` commands as a user runs them."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from ninja_cli.sim import runtime
from ninja_cli.store import Store
from tests.test_cli import one_line_error


def test_rollout_prints_energy_and_cut_mass_and_draws(cli, tiny_store: Store, tmp_path: Path) -> None:
    png = tmp_path / "cut.png"
    out = cli.json(
        "sim",
        "rollout",
        "--data-dir",
        tiny_store.root,
        "--preset",
        "tiny",
        "--index",
        "1",
        "--trajectory",
        "straight",
        "--out",
        png,
    )
    assert out["steps"] == 48 and len(out["energy"]) == 48
    assert (
        out["max_energy"] > 0 and 0 < out["geometric_cut_ratio"] <= 1 and 0 < out["physical_cut_ratio"] <= 1
    )
    assert png.read_bytes()[:4] == b"\x89PNG"


def test_rollout_gif_and_custom_trajectory(cli, tmp_path: Path) -> None:
    traj = tmp_path / "t.json"
    traj.write_text(json.dumps({"start": [0.47, 0.21, 0.0], "actions": [[0.0, 0.1]] * 12}))
    gif = tmp_path / "cut.gif"
    out = cli.json("sim", "rollout", "--core", "none", "--preset", "tiny", "--trajectory", traj, "--out", gif)
    assert out["steps"] == 12
    assert gif.read_bytes()[:3] == b"GIF"


def test_rollout_bad_inputs(cli, tiny_store: Store, tmp_path: Path) -> None:
    d = tiny_store.root
    bad = tmp_path / "bad.json"
    bad.write_text('{"start": [0.5]}')
    one_line_error(cli("sim", "rollout", "--data-dir", d, "--trajectory", bad), "bad.json", "expected")
    one_line_error(cli("sim", "rollout", "--data-dir", d, "--trajectory", "zigzag"), "use straight, init")
    one_line_error(cli("sim", "rollout", "--data-dir", d, "--index", "99"), "out of range")
    one_line_error(cli("sim", "rollout", "--data-dir", d, "--dim", "4"), "--dim")
    one_line_error(cli("sim", "rollout", "--data-dir", d, "--out", tmp_path / "x.jpg"), ".png or .gif")
    one_line_error(cli("sim", "rollout", "--core", "cores@v7", "--data-dir", d), "no such version")
    one_line_error(cli("sim", "rollout", "--data-dir", d, "--arch", "tpu"), "--arch")


def test_cuda_without_a_gpu_is_a_one_line_error(cli) -> None:
    """Taichi itself would fall back to the CPU with a warning; the commands say so and stop."""
    ti = runtime.import_taichi()
    if ti.lang.misc.is_arch_supported(ti.cuda):
        pytest.skip("a CUDA device is present")
    for command in (("sim", "bench"), ("sim", "grad-check"), ("sim", "rollout", "--core", "none")):
        one_line_error(cli(*command, "--arch", "cuda"), "CUDA was requested")
    one_line_error(cli("sim", "bench", "--arch", "tpu"), "--arch")


def test_grad_check_passes_and_compiles_without_autodiff_warnings(tmp_path: Path) -> None:
    """2D autodiff vs finite differences; any 'Loading variable … before anything is stored'
    warning while compiling gradient kernels means silently wrong gradients and fails this."""
    exe = Path(sys.executable).with_name("roboninja")
    env = {**os.environ, "XDG_CACHE_HOME": str(tmp_path)}  # a cold kernel cache: every kernel compiles
    result = subprocess.run(
        [str(exe), "sim", "grad-check", "--json"], capture_output=True, text=True, timeout=600, env=env
    )
    assert result.returncode == 0, result.stderr
    assert "Loading variable" not in result.stderr
    report = json.loads(result.stdout)
    assert report["max_rel_err"] < 1e-2
    assert len(report["components"]) >= 5
