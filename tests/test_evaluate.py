"""`roboninja evaluate` end to end on the tiny trained store: every method in both envs, the
committed `evaluation` version, Table I files, reuse, resume after a kill, ablations, bad input."""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from ninja_cli.config import ImageConfig, Precision, Preset
from ninja_cli.datasets.coreset import spread_first
from ninja_cli.datasets.models import write_weights
from ninja_cli.errors import NinjaError
from ninja_cli.evaluation.closed_loop import OUTCOMES
from ninja_cli.evaluation.episode_metrics import bootstrap_interval
from ninja_cli.evaluation.factory import METHODS
from ninja_cli.learning.nets.unet import UNet, UNetConfig
from ninja_cli.store import Store, writer
from ninja_cli.store.hashing import manifest_hash
from ninja_cli.store.runs import RUNS_DIR
from tests.replay_buffer_rules import check_episode_dataset
from tests.test_cli import one_line_error

KEYS = {"completion", "cut_mass", "collision_ratio", "energy_mean", "energy_max", "episodes"}
GEOMETRIC = ("--preset", "tiny", "--env", "geometric")


@pytest.fixture()
def store(trained: tuple[Store, dict], tmp_path: Path) -> Store:
    """A writable copy of the tiny trained store."""
    root = tmp_path / "data"
    shutil.copytree(trained[0].root, root, ignore=shutil.ignore_patterns(RUNS_DIR))
    return Store(root)


def test_every_method_in_the_mpm_env(cli, store: Store, tmp_path: Path) -> None:
    out = cli.json(
        "evaluate", "--preset", "tiny", "--env", "mpm", "--split", "eval", "--data-dir", store.root
    )
    assert out["env"] == "mpm" and set(out["table"]) == set(METHODS)
    n_eval = out["table"]["roboninja"]["eval"]["episodes"]
    for method, by_split in out["table"].items():
        cells = by_split["eval"]
        assert set(cells) >= KEYS and cells["episodes"] == n_eval, method
        assert 0.0 <= cells["cut_mass"] <= 1.0 and 0.0 <= cells["completion"] <= 1.0
        assert cells["energy_mean"] > 0 and cells["energy_max"] >= cells["energy_mean"]
    ds = store.open(out["ref"], expect_kind="evaluation")
    g = ds.group
    ends = g["meta/episode_ends"][:]
    assert len(ends) == len(METHODS) * n_eval and ends[-1] == g["data/pose"].shape[0]
    assert np.isfinite(g["data/energy"][:]).all()
    assert set(g["meta/outcome"][:]) <= set(range(len(OUTCOMES)))
    # one estimate before the first move and one after each collision, per episode
    starts = np.r_[0, ends[:-1]]
    collisions = [int(g["data/collision"][s:e].sum()) for s, e in zip(starts, ends, strict=True)]
    per_episode = np.bincount(g["estimate/episode"][:], minlength=len(ends))
    stops_early = g["meta/outcome"][:] == OUTCOMES.index("collisions")
    np.testing.assert_array_equal(per_episode, np.array(collisions) + 1 - stops_early)
    for path in out["tables"]:
        assert Path(path).is_file()
    assert json.loads(Path(out["tables"][2]).read_text()) == json.loads(json.dumps(ds.attrs["table"]))


def test_geometric_env_reuses_an_identical_evaluation_and_writes_a_report(
    cli, store: Store, tmp_path: Path
) -> None:
    args = ("evaluate", *GEOMETRIC, "--methods", "roboninja,greedy", "--data-dir", store.root)
    first = cli.json(*args)
    assert first["table"]["greedy"]["ood"]["energy_mean"] is None  # no energy without material
    again = cli.json(*args, "--report", tmp_path / "report")
    assert again["reused"] and again["ref"] == first["ref"] and again["table"] == first["table"]
    index = Path(again["report"])
    assert index.is_file() and len(list((index.parent / "episodes").glob("*.html"))) == again["episodes"]
    text = cli(*args)
    assert text.exit_code == 0 and "Table I" in text.stdout and "RoboNinja" in text.stdout
    # both rules in one call: the blade evaluation is reused, the paper's tip rule is another one
    both = cli.json(*args, "--collision", "blade,tip", "--report", tmp_path / "both")
    blade, tip = both["evaluations"]
    assert blade["reused"] and blade["ref"] == first["ref"] and first["collision"] == "blade"
    assert tip["ref"] != first["ref"] and tip["collision"] == "tip"
    assert store.open(tip["ref"]).attrs["params"]["collision"] == "tip"
    links = Path(both["report"]).read_text()
    assert "geometric-blade/index.html" in links and "geometric-tip/index.html" in links
    assert (tmp_path / "both" / "geometric-tip" / "index.html").is_file()
    for cells in tip["table"]["greedy"].values():  # every mean inside its bootstrap interval
        for key in ("completion", "cut_mass", "collision_ratio"):
            lo, hi = cells["ci"][key]
            assert lo - 1e-12 <= cells[key] <= hi + 1e-12
    assert "[" in text.stdout  # the terminal table prints the intervals
    md = Path(first["tables"][0]).read_text()
    assert "bootstrap" in md and "] |" in md


def test_evaluations_of_one_call_share_one_pool_and_equal_separate_ones(
    cli, store: Store, tmp_path: Path
) -> None:
    apart_root = tmp_path / "apart"
    shutil.copytree(store.root, apart_root)
    args = ("evaluate", "--preset", "tiny", "--methods", "greedy,non_adaptive", "--split", "eval")
    args += ("--collision", "tip", "--workers", "2")
    together = cli.json(*args, "--env", "geometric,mpm", "--data-dir", store.root)["evaluations"]
    apart = [cli.json(*args, "--env", env, "--data-dir", apart_root) for env in ("geometric", "mpm")]
    assert [e["env"] for e in together] == ["geometric", "mpm"]
    for one, alone in zip(together, apart, strict=True):
        assert not one["reused"] and one["table"] == alone["table"]
    from stages import evaluate as stage

    twice = stage.EvaluationRequest("cores@latest", ["greedy"], ["eval"], "geometric", Preset.tiny)
    with pytest.raises(NinjaError, match="once per call"):
        stage.run_many(store, [twice, twice], stage.RunSettings())


def _as_schema_1(path: Path) -> None:
    """Make a committed evaluation what roboninja wrote before data/action: schema 1, no array."""
    shutil.rmtree(path / "data" / "action")  # its files are read-only, its folders not
    for name in (".zattrs", ".zmetadata"):
        f = path / name
        f.chmod(0o644)
        doc = json.loads(f.read_text())
        if name == ".zmetadata":
            doc["metadata"] = {k: v for k, v in doc["metadata"].items() if not k.startswith("data/action/")}
        attrs = doc if name == ".zattrs" else doc["metadata"][".zattrs"]
        del attrs["manifest"]["data/action"]
        attrs["content_hash"] = manifest_hash(attrs["manifest"])
        attrs["schema"]["version"] = 1
        f.write_text(json.dumps(doc))


def test_the_evaluation_reads_as_a_diffusion_policy_replay_buffer(cli, store: Store) -> None:
    """Issue #19 §8: every row's data/action beside its data/pose, read by the rules of
    diffusion_policy's ReplayBuffer and SequenceSampler (tests/replay_buffer_rules.py: why not
    the library itself); an evaluation from before data/action still opens and verifies, and is
    evaluated again rather than reused."""
    args = ("evaluate", *GEOMETRIC, "--methods", "greedy,roboninja", "--split", "eval")
    first = cli.json(*args, "--data-dir", store.root)
    ds = store.open(first["ref"], expect_kind="evaluation")
    assert ds.attrs["schema"] == {"name": "roboninja.evaluation", "version": 2}
    assert check_episode_dataset(ds.path, ds.attrs["scene"]) == ds.group["data/pose"].shape[0]
    move, action = ds.group["data/move"][:], ds.group["data/action"][:]
    assert (move == 1).any() and (np.abs(action[move == 1, 1]) > np.pi / 2).all()  # retractions
    _as_schema_1(ds.path)
    old = store.open(first["ref"], expect_kind="evaluation", verify=True)
    assert "action" not in old.group["data"]
    verified = cli("data", "verify", first["ref"], "--data-dir", store.root)
    assert verified.exit_code == 0, verified.output
    again = cli.json(*args, "--data-dir", store.root)
    assert not again["reused"] and again["ref"] != first["ref"] and again["table"] == first["table"]
    new = store.open(again["ref"], expect_kind="evaluation")
    assert check_episode_dataset(new.path, new.attrs["scene"]) == len(move)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(0.0, 1.0), min_size=1, max_size=60))
def test_the_bootstrap_interval_brackets_the_mean_and_is_repeatable(values: list[float]) -> None:
    lo, hi = bootstrap_interval(np.array(values))
    assert min(values) - 1e-12 <= lo <= hi <= max(values) + 1e-12
    if len(set(values)) == 1:  # nothing to resample: the interval is the value
        assert lo == pytest.approx(values[0]) and hi == pytest.approx(values[0])
    assert bootstrap_interval(np.array(values)) == (lo, hi)


def test_the_interval_narrows_with_the_paper_counts() -> None:
    rng = np.random.default_rng(1)
    few, many = (rng.random(n) < 0.6 for n in (10, 50))
    assert np.subtract(*bootstrap_interval(many)[::-1]) < np.subtract(*bootstrap_interval(few)[::-1])


def test_the_quick_set_is_the_first_cores_of_each_category() -> None:
    class Cores:
        def category(self, i: int) -> str:
            return "spline" if i < 50 else ("a", "b", "c", "d", "e")[(i - 50) // 10]

    cores = Cores()
    assert spread_first(cores, list(range(50)), 10) == list(range(10))
    ood = spread_first(cores, list(range(50, 100)), 10)
    assert ood == [50, 51, 60, 61, 70, 71, 80, 81, 90, 91]  # 2 of each of the five categories
    assert spread_first(cores, list(range(50, 100)), 7) == [50, 51, 60, 61, 70, 80, 90]
    assert spread_first(cores, list(range(5)), 0) == list(range(5))
    assert spread_first(cores, list(range(5)), 9) == list(range(5))


def _evaluate(root: Path, *extra: str) -> subprocess.Popen:
    exe = str(Path(sys.executable).with_name("roboninja"))
    return subprocess.Popen(
        [
            exe,
            "evaluate",
            *GEOMETRIC,
            "--methods",
            "roboninja,nn",  # a network and a database: both kinds of payload resume
            "--batch",
            "1",
            "--data-dir",
            str(root),
            "--json",
            *extra,
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def test_a_killed_evaluation_resumes_to_the_same_table(store: Store, tmp_path: Path) -> None:
    twin = tmp_path / "twin"
    shutil.copytree(store.root, twin)
    proc = _evaluate(store.root)
    deadline = time.monotonic() + 300

    def finished_parts() -> list[Path]:  # not the dot-named temporary a part is written to first
        return [p for p in (store.root / RUNS_DIR).glob("evaluate-*/*.npz") if not p.name.startswith(".")]

    while time.monotonic() < deadline and not finished_parts():
        assert proc.poll() is None, proc.stderr.read()
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not store.versions("evaluation")
    resumed = _evaluate(store.root)
    fresh = _evaluate(twin)
    out_resumed, out_fresh = (json.loads(p.communicate(timeout=600)[0]) for p in (resumed, fresh))
    assert out_resumed["resumed"] >= 1 and out_fresh["resumed"] == 0
    assert out_resumed["table"] == out_fresh["table"]
    assert not list((store.root / RUNS_DIR).glob("evaluate-*"))  # the run area goes once committed


def test_ablation_sweeps_plot_cut_mass_and_collisions(cli, store: Store) -> None:
    out = cli.json(
        "evaluate", *GEOMETRIC, "--ablate", "retract-steps", "--split", "eval", "--data-dir", store.root
    )
    assert out["values"] == [4, 6, 8, 10, 14, 18] and len(out["results"]) == 6
    assert all(0.0 <= r["eval"]["cut_mass"] <= 1.0 for r in out["results"])
    assert Path(out["figure"]).stat().st_size > 10_000 and Path(out["data"]).is_file()
    assert not store.versions("evaluation")  # sweeps commit nothing


def test_bad_inputs_give_one_line_errors(cli, store: Store) -> None:
    d = ("--data-dir", store.root)
    one_line_error(
        cli("evaluate", *GEOMETRIC, "--split", "custom", *d), "no 'custom' cores", "--split eval,ood"
    )
    one_line_error(cli("evaluate", *GEOMETRIC, "--methods", "roboninja,magic", *d), "magic")
    one_line_error(cli("evaluate", *GEOMETRIC, "--env", "lab", *d), "lab")
    one_line_error(cli("evaluate", *GEOMETRIC, "--collision", "spine", *d), "spine", "blade, tip")
    one_line_error(cli("evaluate", *GEOMETRIC, "--collision", "tip,spine", *d), "spine")
    one_line_error(cli("evaluate", *GEOMETRIC, "--env", "geometric,", "--collision", ",", *d), "--collision")
    one_line_error(cli("evaluate", *GEOMETRIC, "--limit", "-1", *d), "--limit")
    one_line_error(
        cli("evaluate", *GEOMETRIC, "--env", "geometric,mpm", "--ablate", "threshold", *d), "one env"
    )
    one_line_error(cli("evaluate", *GEOMETRIC, "--ablate", "speed", *d), "--ablate")
    one_line_error(cli("evaluate", *GEOMETRIC, "--threshold", "1.5", *d), "threshold")
    one_line_error(cli("evaluate", *GEOMETRIC, "--policy", "estimator@latest", *d), "estimator")
    # an estimator of another image window than the policies'
    wide = ImageConfig(resolution=64)
    with writer(store, "estimator", stage="test", params={}) as w:
        write_weights(w, UNet(UNetConfig(resolution=64)))
        w.array("history/train_loss", np.zeros(1))
        w.array("prior/p_core", np.zeros((64, 64), np.float32))
        w.attrs.update(training={}, image=wide.__dict__, metrics={}, extra_cores=0)
    one_line_error(cli("evaluate", *GEOMETRIC, "--methods", "greedy", *d), "64 px", "32 px")


def test_imported_cores_are_evaluated_as_the_custom_split(cli, store: Store, tmp_path: Path) -> None:
    contour = np.array([[0.5, 0.06], [0.5525, 0.06], [0.5525, 0.13], [0.5, 0.13]])
    core_file = tmp_path / "seed.csv"
    core_file.write_text("x,y\n" + "\n".join(f"{x},{y}" for x, y in contour))
    imported = cli.json("import-cores", core_file, "--preset", "tiny", "--data-dir", store.root)
    out = cli.json(
        "evaluate",
        *GEOMETRIC,
        "--cores",
        imported["ref"],
        "--split",
        "custom",
        "--methods",
        "greedy,nn",
        "--data-dir",
        store.root,
    )
    assert set(out["table"]) == {"greedy", "nn"} and out["table"]["nn"]["custom"]["episodes"] == 1


def test_roboninja_runs_ahead_on_its_staged_policy_and_evaluate_resumes_it(
    store: Store, cli, tmp_path: Path
) -> None:
    """`roboninja train` holds the adaptive policy written but unpublished while it waits for RL
    (`before_publish`); `_Ahead` runs RoboNinja's episodes on that staged version, and once it is
    published and `policy@latest`, evaluate resumes them to a fresh evaluation's table, to the bit."""
    from ninja_cli.datasets.models import load_network
    from ninja_cli.store.store import STAGED
    from stages import train as training

    adaptive = store.newest("policy", kind="adaptive")
    assert adaptive is not None
    net = load_network(adaptive)
    with torch.no_grad():  # a policy no committed version is: its episodes cannot come from one
        next(net.parameters()).mul_(1.01)
    ahead = training.EvaluateAhead(("geometric",), ("tip",), workers=2)
    idle = training._Ahead(
        store, "cores@latest", Preset.tiny, Precision.fp32, ahead, {"estimator": True}, None
    )
    staged_hashes = []

    def before_publish(staged) -> None:
        assert staged.version == STAGED and store.newest("policy", kind="adaptive") == adaptive
        idle.policies["roboninja"] = staged
        while idle():
            pass
        staged_hashes.append(staged.content_hash)

    user_attrs = {k: adaptive.attrs[k] for k in ("image", "kind", "scene", "validation", "training")}
    with writer(store, "policy", stage="test", params={}, before_publish=before_publish) as w:
        write_weights(w, net)
        w.array("history/train_loss", np.zeros(1))
        w.array("history/val_loss", np.zeros(1))
        w.attrs.update(user_attrs)
    assert w.dataset is not None and staged_hashes == [w.dataset.content_hash]
    assert idle.error is None and idle.episodes > 0
    twin = tmp_path / "twin"
    shutil.copytree(store.root, twin, ignore=shutil.ignore_patterns(RUNS_DIR))
    args = ("evaluate", *GEOMETRIC, "--collision", "tip", "--methods", "roboninja,greedy", "--workers", "2")
    resumed = cli.json(*args, "--precision", "fp32", "--data-dir", store.root)
    fresh = cli.json(*args, "--precision", "fp32", "--data-dir", twin)
    assert resumed["models"]["roboninja"] == w.dataset.ref
    assert resumed["resumed"] == idle.episodes == resumed["episodes"] and fresh["resumed"] == 0
    assert resumed["table"] == fresh["table"]


def test_episodes_run_ahead_are_resumed_to_the_same_table(store: Store, cli, tmp_path: Path) -> None:
    """What `roboninja train --evaluate-ahead` runs while it waits (`evaluate.run_ahead`, the
    committed methods only, stopped between jobs) is what the later evaluate would have made:
    that evaluate resumes it, and its Table I is a fresh evaluation's to the bit."""
    from stages import evaluate as stage
    from stages import train as training

    twin = tmp_path / "twin"
    shutil.copytree(store.root, twin)
    ahead = training.EvaluateAhead(("mpm",), ("tip",), workers=2)
    done = {"estimator": True, "non_adaptive": True}
    idle = training._Ahead(store, "cores@latest", Preset.tiny, Precision.fp32, ahead, done, None)
    assert idle() and idle.episodes >= 1  # one job: greedy on the first batch of cores
    assert not store.versions("evaluation")
    args = ("evaluate", "--preset", "tiny", "--env", "mpm", "--collision", "tip", "--workers", "2")
    resumed = cli.json(*args, "--precision", "fp32", "--data-dir", store.root)
    fresh = cli.json(*args, "--precision", "fp32", "--data-dir", twin)
    assert resumed["resumed"] == idle.episodes and fresh["resumed"] == 0
    assert resumed["table"] == fresh["table"]
    assert not training._Ahead(store, "cores@latest", Preset.tiny, Precision.fp32, ahead, {}, None)()
    with pytest.raises(NinjaError):  # a request run ahead is checked like evaluate's
        next(
            stage.run_ahead(
                store,
                stage.EvaluationRequest(
                    "cores@latest", ["greedy"], ["eval"], "mpm", Preset.tiny, estimator="estimator@v99"
                ),
                stage.RunSettings(),
            )
        )
