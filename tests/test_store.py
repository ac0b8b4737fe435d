"""The versioned store: round trips, references, schema checks, verify, atomicity, concurrency."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
import zarr
from hypothesis import given, settings
from hypothesis import strategies as st

from ninja_cli.datasets.coreset import CoreSet
from ninja_cli.errors import RefError, SchemaError
from ninja_cli.store import Store, parse_ref, writer
from ninja_cli.store.attrs import json_safe
from ninja_cli.store.commit import STAGING_DIR
from ninja_cli.store.inspect import lineage, verify_version
from ninja_cli.store.schemas import COMMON_ATTRS, EVALUATION, validate_group

REPO = Path(__file__).resolve().parents[1]

# A child process that commits a `cores` dataset built from random arrays. The arrays must
# satisfy the cores schema; their content is arbitrary. `SLOW_PUBLISH` makes the commit pause
# just before the rename so a test can kill it at that exact point.
WRITER_SCRIPT = textwrap.dedent(
    """
    import sys, time, numpy as np
    from ninja_cli.store import Store, writer
    from ninja_cli.store import commit

    root, rows, tag = sys.argv[1], int(sys.argv[2]), sys.argv[3]
    if tag == "slow-publish":
        original = commit._publish
        def slow(*args, **kwargs):
            print("publishing", flush=True)
            time.sleep(30)
            return original(*args, **kwargs)
        commit._publish = slow
    rng = np.random.default_rng(0)
    with writer(Store(root), "cores", stage="test", params={"tag": tag}) as w:
        print("staging", flush=True)
        w.array("contour/xy", rng.random((rows, 2)))
        w.array("contour/ends", np.array([rows], np.int64))
        w.array("image/mask", rng.integers(0, 2, (1, 8, 8), dtype=np.uint8))
        w.array("image/sdf", rng.random((1, 8, 8), dtype=np.float32))
        w.array("mesh/vertices", rng.random((rows, 3)))
        w.array("mesh/vertex_ends", np.array([rows], np.int64))
        w.array("mesh/faces", rng.integers(0, rows, (rows, 3), dtype=np.int32))
        w.array("mesh/face_ends", np.array([rows], np.int64))
        w.array("meta/split", np.zeros(1, np.int8))
        w.array("meta/category", np.zeros(1, np.int8))
        w.array("meta/params", rng.random((1, 4)))
        w.attrs.update(splits=["train"], categories=["spline3"], param_names={}, image={}, scene={},
                       sources=[""])
    print("done", w.dataset.ref, flush=True)
    """
)


def run_writer(root: Path, rows: int = 1000, tag: str = "plain") -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-c", WRITER_SCRIPT, str(root), str(rows), tag],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=REPO,
    )


def test_round_trip_reads_back_what_was_written(tiny_store: Store) -> None:
    """The committed cores come back with their splits, contours and provenance attributes."""
    ds = tiny_store.open("cores@latest")
    cores = CoreSet(ds)
    assert len(cores) == 11
    assert cores.indices("train") == [0, 1, 2, 3]
    assert ds.attrs["schema"] == {"name": "roboninja.cores", "version": 1}
    assert ds.attrs["stage"] == "gen-cores"
    assert ds.attrs["params"]["cores"]["n_train"] == 4
    assert ds.attrs["parents"] == []
    assert len(ds.content_hash) == 64
    group = zarr.open_consolidated(str(ds.path), mode="r", zarr_format=2)  # plain zarr v2 reader
    assert group["image/mask"].shape == (11, 32, 32)


def test_version_folders_are_read_only_after_commit(tiny_store: Store) -> None:
    """Committed files are write-protected so nothing edits a version by accident."""
    ds = tiny_store.open("cores@v1")
    files = [p for p in ds.path.rglob("*") if p.is_file()]
    assert files and all(not (p.stat().st_mode & 0o222) for p in files)


def test_references_resolve_by_number_latest_and_hash(fresh_store: Store) -> None:
    """v1, latest and hash prefixes name the right versions; unknown ones fail clearly."""
    for tag in ("a", "b"):
        proc = run_writer(fresh_store.root, rows=10 + len(tag) * (tag == "b"), tag=tag)
        assert proc.wait(60) == 0, proc.stderr.read()
    v1, v2 = fresh_store.open("cores@v1"), fresh_store.open("cores@v2")
    assert fresh_store.resolve("cores@latest") == ("cores", 2)
    assert fresh_store.resolve("cores") == ("cores", 2)
    assert fresh_store.resolve(f"cores@{v1.content_hash[:8]}") == ("cores", 1)
    assert fresh_store.resolve(f"cores@{v2.content_hash[:8].upper()}") == ("cores", 2)
    with pytest.raises(RefError, match="no such version"):
        fresh_store.resolve("cores@v9")
    with pytest.raises(RefError, match="no 'demos' datasets"):
        fresh_store.resolve("demos@latest")
    with pytest.raises(RefError, match="bad dataset reference"):
        parse_ref("cores@vv1")


def test_identical_content_hash_prefix_resolves_to_oldest(fresh_store: Store) -> None:
    """Two versions with the same arrays share a hash; the reference picks the first."""
    for _ in range(2):
        proc = run_writer(fresh_store.root, rows=10)
        assert proc.wait(60) == 0, proc.stderr.read()
    v1 = fresh_store.open("cores@v1")
    assert fresh_store.open("cores@v2").content_hash == v1.content_hash
    assert fresh_store.resolve(f"cores@{v1.content_hash[:6]}") == ("cores", 1)


@settings(deadline=None, max_examples=30)
@given(st.text(min_size=1, max_size=12))
def test_parse_ref_never_crashes(text: str) -> None:
    """Any string parses or raises RefError, never anything else."""
    try:
        ref = parse_ref(text)
    except RefError:
        return
    assert parse_ref(str(ref)) == ref


def test_verify_names_the_array_whose_chunk_changed(tmp_path: Path) -> None:
    """Flipping one byte in a chunk file makes verify report that array and no other."""
    proc = run_writer(tmp_path, rows=50)
    assert proc.wait(60) == 0, proc.stderr.read()
    store = Store(tmp_path)
    assert verify_version(store, "cores", 1).ok
    chunk = tmp_path / "cores" / "v1" / "meta" / "params" / "0.0"
    chunk.chmod(0o644)
    data = bytearray(chunk.read_bytes())
    data[len(data) // 2] ^= 0xFF
    chunk.write_bytes(bytes(data))
    result = verify_version(store, "cores", 1)
    assert not result.ok
    assert len(result.problems) == 1 and "meta/params" in result.problems[0]


def test_verify_detects_a_missing_chunk(tmp_path: Path) -> None:
    """A deleted chunk reads back as fill values, which no longer match the hash."""
    proc = run_writer(tmp_path, rows=50)
    assert proc.wait(60) == 0
    (tmp_path / "cores" / "v1" / "mesh" / "vertices" / "0.0").unlink()
    result = verify_version(Store(tmp_path), "cores", 1)
    assert not result.ok and "mesh/vertices" in result.problems[0]


def test_foreign_zarr_is_rejected_with_a_clear_message(tmp_path: Path) -> None:
    """A zarr group that roboninja did not write cannot be opened as a dataset."""
    (tmp_path / "cores").mkdir()
    g = zarr.open_group(str(tmp_path / "cores" / "v1"), mode="w", zarr_format=2)
    g.create_array("x", shape=(3,), dtype="f8")
    zarr.consolidate_metadata(str(tmp_path / "cores" / "v1"), zarr_format=2)
    with pytest.raises(SchemaError, match="foreign zarr"):
        Store(tmp_path).open("cores@v1")


def test_zarr_format_3_is_rejected(tmp_path: Path) -> None:
    (tmp_path / "cores").mkdir()
    zarr.open_group(str(tmp_path / "cores" / "v1"), mode="w", zarr_format=3)
    with pytest.raises(SchemaError, match="format 3"):
        Store(tmp_path).open("cores@v1")


def _edit_attrs(path: Path, edit) -> None:
    """Rewrite a committed version's root attributes in both .zattrs and .zmetadata."""
    for name in (".zattrs", ".zmetadata"):
        f = path / name
        f.chmod(0o644)
        doc = json.loads(f.read_text())
        target = doc if name == ".zattrs" else doc["metadata"][".zattrs"]
        edit(target)
        f.write_text(json.dumps(doc))


def test_older_schema_names_the_command_to_regenerate(tmp_path: Path) -> None:
    proc = run_writer(tmp_path, rows=10)
    assert proc.wait(60) == 0
    _edit_attrs(tmp_path / "cores" / "v1", lambda a: a["schema"].update(version=0))
    with pytest.raises(SchemaError, match=r"older schema cores/0.*roboninja gen-cores"):
        Store(tmp_path).open("cores@v1")


def test_an_older_schema_still_reads_without_the_arrays_added_since(tmp_path: Path) -> None:
    """evaluation/1 has no data/action (added in /2): it opens; a /2 or a new write without it does not."""
    group = zarr.open_group(str(tmp_path / "g"), mode="w", zarr_format=2)
    for path, spec in EVALUATION.arrays.items():
        if path != "data/action":
            group.create_array(path, shape=(0,) * spec.ndim, dtype=spec.dtype)
    group.attrs.update(dict.fromkeys(COMMON_ATTRS + EVALUATION.attrs, 0))
    group.attrs["schema"] = {"name": EVALUATION.name, "version": 1}
    validate_group(group, "evaluation", "old")
    group.attrs["schema"] = {"name": EVALUATION.name, "version": 2}
    with pytest.raises(SchemaError, match="missing array 'data/action'"):
        validate_group(group, "evaluation", "new")
    with pytest.raises(SchemaError, match="missing array 'data/action'"):
        validate_group(group, "evaluation", "staged", committed=False)
    group.attrs["schema"] = {"name": EVALUATION.name, "version": 0}
    with pytest.raises(SchemaError, match="older schema evaluation/0, this roboninja reads evaluation/1, "):
        validate_group(group, "evaluation", "older")


def test_missing_array_is_a_schema_error(tmp_path: Path) -> None:
    proc = run_writer(tmp_path, rows=10)
    assert proc.wait(60) == 0
    meta = tmp_path / "cores" / "v1" / ".zmetadata"
    meta.chmod(0o644)
    doc = json.loads(meta.read_text())
    doc["metadata"] = {k: v for k, v in doc["metadata"].items() if not k.startswith("image/sdf")}
    meta.write_text(json.dumps(doc))
    with pytest.raises(SchemaError, match="missing array 'image/sdf'"):
        Store(tmp_path).open("cores@v1")


def test_writer_rejects_data_that_breaks_the_schema(fresh_store: Store) -> None:
    """A stage that forgets an array gets a SchemaError and leaves no version behind."""
    with (
        pytest.raises(SchemaError, match="missing"),
        writer(fresh_store, "cores", stage="t", params={}) as w,
    ):
        w.array("contour/xy", np.zeros((3, 2)))
    assert fresh_store.versions("cores") == []
    assert list((fresh_store.root / STAGING_DIR).iterdir()) == []


def test_sigkill_before_publish_leaves_no_visible_version(tmp_path: Path) -> None:
    """Kill the writer right before its rename: no version, and the next write gets v1."""
    proc = run_writer(tmp_path, rows=2000, tag="slow-publish")
    line = ""
    while "publishing" not in line:
        line = proc.stdout.readline()
        assert line or proc.poll() is None, proc.stderr.read()
    proc.send_signal(signal.SIGKILL)
    proc.wait(10)
    store = Store(tmp_path)
    assert store.versions("cores") == []
    assert len(list((tmp_path / STAGING_DIR).iterdir())) == 1  # the dead writer's folder
    again = run_writer(tmp_path, rows=10)
    assert again.wait(60) == 0, again.stderr.read()
    assert store.versions("cores") == [1]
    assert verify_version(store, "cores", 1).ok
    assert list((tmp_path / STAGING_DIR).iterdir()) == []  # the stale folder was cleaned up


@pytest.mark.parametrize("delay", [0.05, 0.3, 0.6, 0.9])
def test_sigkill_at_any_moment_never_shows_a_partial_version(tmp_path: Path, delay: float) -> None:
    """Kill a writer after `delay` seconds: either no version or a complete, verified one."""
    proc = run_writer(tmp_path, rows=200_000)
    time.sleep(delay)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(10)
    store = Store(tmp_path)
    for v in store.versions("cores"):
        assert verify_version(store, "cores", v).ok
    again = run_writer(tmp_path, rows=10)
    assert again.wait(60) == 0, again.stderr.read()
    assert all(verify_version(store, "cores", v).ok for v in store.versions("cores"))


def test_concurrent_writers_get_distinct_versions(tmp_path: Path) -> None:
    """Four processes committing at once end up as v1..v4, all intact."""
    procs = [run_writer(tmp_path, rows=20_000, tag=f"w{i}") for i in range(4)]
    outputs = []
    for p in procs:
        assert p.wait(120) == 0, p.stderr.read()
        outputs.append(p.stdout.read().split()[-1])
    assert sorted(outputs) == ["cores@v1", "cores@v2", "cores@v3", "cores@v4"]
    store = Store(tmp_path)
    tags = {store.open(f"cores@v{v}").attrs["params"]["tag"] for v in range(1, 5)}
    assert tags == {"w0", "w1", "w2", "w3"}


def test_lineage_follows_parents(tmp_path: Path) -> None:
    """A child records its parent's hash; lineage walks to it, and flags a vanished parent."""
    proc = run_writer(tmp_path, rows=10)
    assert proc.wait(60) == 0
    store = Store(tmp_path)
    parent = store.open("cores@v1")
    with writer(store, "cores", stage="child", params={}, parents=[parent]) as w:
        for path in parent.attrs["manifest"]:
            w.array(path, parent.group[path][...])
        w.attrs.update(
            {k: parent.attrs[k] for k in ("splits", "categories", "param_names", "image", "scene", "sources")}
        )
    child = w.dataset
    assert child is not None and child.ref == "cores@v2"
    assert child.attrs["parents"] == [parent.as_parent()]
    tree = lineage(store, child)
    assert [p["ref"] for p in tree["parents"]] == ["cores@v1"]
    assert "error" not in tree["parents"][0]
    parent_dir = tmp_path / "cores" / "v1"
    parent_dir.rename(tmp_path / "cores" / "old")
    tree = lineage(store, child)
    assert "missing" in tree["parents"][0]["error"]


def test_json_safe_refuses_nan_and_converts_numpy() -> None:
    assert json_safe({"a": np.float32(1.5), "b": (np.int64(2),), "c": np.array([1, 2])}) == {
        "a": 1.5,
        "b": [2],
        "c": [1, 2],
    }
    with pytest.raises(ValueError, match="not finite"):
        json_safe({"x": float("nan")})
