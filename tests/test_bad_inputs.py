"""Every bad input is one line (issue #18 §5): one table over every command's options, run on a
copy of the tiny trained store, so each case fails on the bad value itself and not on something
the store lacks. A bad value must exit 2 with one `error:` line, no traceback, and leave the store
byte for byte as it was."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
import typer

from ninja_cli.cli import app
from ninja_cli.store import Store
from ninja_cli.store.runs import RUNS_DIR
from tests.test_cli import one_line_error

BAD = "/etc/hostname/below-a-file"  # a path under a file: no folder can be made there
NO_DATA_DIR = {("sim", "bench")}  # commands without a store
CASES: list[tuple[str, ...]] = [
    ("gen-cores", "--preset", "bogus"),
    ("gen-cores", "--seed", "-1"),
    ("gen-cores", "--n-train", "-1"),
    ("gen-cores", "--resolution", "0"),
    ("gen-cores", "--contour-samples", "2"),
    ("gen-cores", "--meters-per-unit", "0"),
    ("import-cores", "/nonexistent.csv"),
    ("import-cores", "--units", "bogus", "x.csv"),
    ("optimize-demos", "--cores", "cores@v99"),
    ("optimize-demos", "--preset", "tiny", "--iters", "0"),
    ("optimize-demos", "--preset", "tiny", "--lr", "-1"),
    ("optimize-demos", "--preset", "tiny", "--energy-weight", "-1"),
    ("optimize-demos", "--preset", "tiny", "--dim", "4"),
    ("optimize-demos", "--preset", "tiny", "--workers", "0"),
    ("optimize-demos", "--preset", "tiny", "--max-failures", "-1"),
    ("augment-tolerance", "--preset", "tiny", "--seed", "-1"),
    ("augment-tolerance", "--preset", "tiny", "--tolerance-range", "-1"),
    ("augment-tolerance", "--preset", "tiny", "--funnel-std", "-1"),
    ("augment-tolerance", "--preset", "tiny", "--samples-per-step", "0"),
    ("augment-tolerance", "--demos", "demos@v9"),
    ("train-estimator", "--preset", "tiny", "--epochs", "0"),
    ("train-estimator", "--preset", "tiny", "--extra-cores", "-1"),
    ("train-estimator", "--preset", "tiny", "--shapes", "bogus"),
    ("train-estimator", "--preset", "tiny", "--core-weight", "0"),
    ("train-estimator", "--preset", "tiny", "--contacts", "bogus"),
    ("train-estimator", "--preset", "tiny", "--device", "tpu"),
    ("train-estimator", "--preset", "tiny", "--tensorboard", BAD),
    ("train-policy", "--kind", "bogus"),
    ("train-policy", "--preset", "tiny", "--kind", "rl", "--seed", "-1"),
    ("train-policy", "--preset", "tiny", "--seed", "-1"),
    ("train-policy", "--preset", "tiny", "--epochs", "0"),
    ("train-policy", "--preset", "tiny", "--tensorboard", BAD),
    ("train-policy", "--data", "policy-data@v9"),
    ("train", "--preset", "tiny", "--workers", "0"),
    ("train", "--preset", "tiny", "--estimator", "estimator@v9"),
    ("train", "--preset", "tiny", "--tensorboard", BAD),
    ("train", "--preset", "tiny", "--executor", "bogus"),
    ("evaluate", "--preset", "tiny", "--methods", "bogus"),
    ("evaluate", "--preset", "tiny", "--env", "bogus"),
    ("evaluate", "--preset", "tiny", "--split", "bogus"),
    ("evaluate", "--preset", "tiny", "--threshold", "2"),
    ("evaluate", "--preset", "tiny", "--retract-steps", "1000000"),
    ("evaluate", "--preset", "tiny", "--retract-steps", "-1"),
    ("evaluate", "--preset", "tiny", "--tolerance-increment", "-1"),
    ("evaluate", "--preset", "tiny", "--max-moves", "1000000000"),
    ("evaluate", "--preset", "tiny", "--report", BAD),
    ("evaluate", "--preset", "tiny", "--limit", "-1"),
    ("evaluate", "--preset", "tiny", "--workers", "0"),
    ("evaluate", "--preset", "tiny", "--collision", "bogus"),
    ("evaluate", "--preset", "tiny", "--ablate", "bogus"),
    ("evaluate", "--preset", "tiny", "--methods", "rl", "--policy", "policy@v1"),
    ("deploy", "--robot", "bogus"),
    ("deploy", "--robot", "sim", "--angles", "abc"),
    ("deploy", "--robot", "sim", "--index", "-5"),
    ("deploy", "--robot", "sim", "--threshold", "2"),
    ("deploy", "--robot", "sim", "--max-moves", "0"),
    ("deploy", "--robot", "sim", "--method", "bogus"),
    ("deploy", "--robot", "sim", "--config", "/nonexistent.toml"),
    ("data", "ls", "--data-dir", "/etc/hostname"),
    ("data", "show", "cores@v99"),
    ("data", "verify", "nope@"),
    ("data", "lineage", "cores@zz"),
    ("data", "export", "estimator@v1", BAD),
    ("data", "import", "/nonexistent"),
    ("sim", "rollout", "--index", "999"),
    ("sim", "rollout", "--trajectory", "/nonexistent.json"),
    ("sim", "grad-check", "--dim", "5"),
    ("sim", "bench", "--arch", "tpu"),
    ("sensor", "serve", "--source", "bogus"),
    ("sensor", "serve", "--source", "synthetic", "--rate", "0"),
    ("sensor", "serve", "--source", "replay", "--file", "/nonexistent.csv"),
    ("sensor", "listen", "--seconds", "-1"),
    ("sensor", "listen", "--port", "70000"),
    ("sensor", "calibrate", "--seconds", "0"),
    ("sensor", "calibrate", "--phases", "bogus"),
    ("sensor", "keygen", "--out", BAD),
]


def _commands(group=None, path: tuple[str, ...] = ()) -> set[tuple[str, ...]]:
    group = group or typer.main.get_command(app)
    found = set()
    for name, command in group.commands.items():
        if hasattr(command, "commands"):
            found |= _commands(command, (*path, name))
        else:
            found.add((*path, name))
    return found


def _command_of(case: tuple[str, ...]) -> tuple[str, ...]:
    return case[:2] if case[0] in {"data", "sim", "sensor"} else case[:1]


def _snapshot(root: Path) -> dict[str, tuple[int, int]]:
    return {str(p.relative_to(root)): (p.stat().st_size, p.stat().st_mtime_ns) for p in root.rglob("*")}


@pytest.fixture(scope="module")
def store(trained: tuple[Store, dict], tmp_path_factory: pytest.TempPathFactory) -> Store:
    root = tmp_path_factory.mktemp("bad_inputs") / "data"
    shutil.copytree(trained[0].root, root, ignore=shutil.ignore_patterns(RUNS_DIR))
    return Store(root)


def test_the_table_covers_every_command() -> None:
    missing = _commands() - {_command_of(case) for case in CASES}
    assert not missing, f"no bad-input case for: {sorted(' '.join(c) for c in missing)}"


@pytest.mark.parametrize("case", CASES, ids=" ".join)
def test_a_bad_value_is_one_line_and_changes_nothing(cli, store: Store, case: tuple[str, ...]) -> None:
    args = list(case)
    if "--data-dir" not in args and _command_of(case) not in NO_DATA_DIR and case[0] != "sensor":
        args += ["--data-dir", str(store.root)]
    before = _snapshot(store.root)
    one_line_error(cli(*args))
    assert _snapshot(store.root) == before
