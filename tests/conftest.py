"""Shared fixtures: a tiny store and a tiny trained store per session, a CLI runner that
separates stdout from stderr.

The suite runs on pytest-xdist workers (pyproject's addopts), one per core. Each worker keeps to
one compute thread, so two workers on two cores do not oversubscribe them (a second torch thread
on a busy core made policy calls 12× slower), and the trained store is built once, by whichever
worker asks first, and shared read-only with the others.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

if os.environ.get("PYTEST_XDIST_WORKER"):  # before torch, numpy or taichi read it
    os.environ.setdefault("OMP_NUM_THREADS", "1")

import pytest
from filelock import FileLock
from typer.testing import CliRunner

from ninja_cli import presets
from ninja_cli.cli import app
from ninja_cli.config import Preset, SceneConfig
from ninja_cli.store import Store
from stages import gen_cores


@pytest.fixture(autouse=True)
def signal_handlers_restored():
    """A test leaves SIGINT as it found it: one that left it ignored made a later test's Ctrl-C
    helper, which inherits it, ignore Ctrl-C. SIGTERM is put back too, unchecked: `ray.init`
    installs a handler of its own that `ray.shutdown` leaves."""
    before = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    yield
    left = signal.getsignal(signal.SIGINT)
    for sig, handler in before.items():
        signal.signal(sig, handler)
    assert left is before[signal.SIGINT], f"the test left SIGINT handled by {left!r}"


@pytest.fixture(scope="session")
def tiny_store(tmp_path_factory: pytest.TempPathFactory) -> Store:
    """A store holding one tiny `cores` version (read-only: tests must not write to it)."""
    store = Store(tmp_path_factory.mktemp("tiny_store") / "data")
    gen_cores.run(store, presets.cores(Preset.tiny), SceneConfig())
    return store


@pytest.fixture()
def fresh_store(tmp_path: Path) -> Store:
    return Store(tmp_path / "data")


class Cli:
    """Invoke the app in-process; `json()` parses stdout."""

    def __init__(self) -> None:
        self.runner = CliRunner()

    def __call__(self, *args: str, env: dict[str, str] | None = None):
        return self.runner.invoke(app, [str(a) for a in args], env=env)

    def json(self, *args: str) -> dict:
        result = self(*args, "--json")
        assert result.exit_code == 0, result.output
        return json.loads(result.stdout)


@pytest.fixture()
def cli() -> Cli:
    return Cli()


@pytest.fixture(scope="session")
def trained(tmp_path_factory: pytest.TempPathFactory) -> tuple[Store, dict]:
    """One `roboninja train --preset tiny --precision fp32` from fresh tiny cores (read-only for
    the tests)."""
    if not os.environ.get("PYTEST_XDIST_WORKER"):  # one process (-n 0): nothing to share
        store = Store(tmp_path_factory.mktemp("trained") / "data")
        return store, _train_tiny(store)
    shared = tmp_path_factory.getbasetemp().parent  # this run's directory, common to its workers
    with FileLock(shared / "trained.lock"):
        done = shared / "trained.json"
        if done.is_file():
            return Store(shared / "trained" / "data"), json.loads(done.read_text())
        store = Store(shared / "trained" / "data")
        output = _train_tiny(store)
        done.write_text(json.dumps(output))
    return store, output


def _train_tiny(store: Store) -> dict:
    gen_cores.run(store, presets.cores(Preset.tiny), SceneConfig())
    result = subprocess.run(
        [
            str(Path(sys.executable).with_name("roboninja")),
            "train",
            "--preset",
            "tiny",
            "--precision",
            "fp32",  # the float32 path, forced, whatever the CI machine's bf16 units
            "--data-dir",
            str(store.root),
            "--json",
        ],
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    return json.loads(result.stdout)
