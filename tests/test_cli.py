"""The `roboninja` command line, as a user runs it: every command, JSON output, errors."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from ninja_cli.store import Store


def test_help_lists_only_working_commands(cli) -> None:
    result = cli("--help")
    assert result.exit_code == 0
    for command in (
        "gen-cores",
        "import-cores",
        "data",
        "sim",
        "optimize-demos",
        "augment-tolerance",
        "train-estimator",
        "train-policy",
        "train",
        "evaluate",
        "sensor",
        "deploy",
    ):
        assert command in result.stdout
    listed = {
        line.split()[1]
        for line in result.stdout.splitlines()
        if line.startswith("│ ") and len(line.split()) > 1
    }
    assert "pipeline" not in listed


def test_python_dash_m_works() -> None:
    result = subprocess.run([sys.executable, "-m", "ninja_cli", "--version"], capture_output=True, text=True)
    assert result.returncode == 0 and result.stdout.startswith("roboninja ")


def test_gen_cores_json_prints_the_new_reference(cli, tmp_path: Path) -> None:
    data = tmp_path / "d"
    first = cli.json("gen-cores", "--preset", "tiny", "--data-dir", data)
    second = cli.json("gen-cores", "--preset", "tiny", "--n-train", "1", "--seed", "3", "--data-dir", data)
    assert (first["ref"], second["ref"]) == ("cores@v1", "cores@v2")
    assert first["counts"]["train/spline3"] == 4 and second["counts"]["train/spline3"] == 1
    assert sum(first["counts"].values()) == first["n_cores"] == 11


def test_gen_cores_export_meshes(cli, tmp_path: Path) -> None:
    out = cli.json(
        "gen-cores", "--preset", "tiny", "--data-dir", tmp_path / "d", "--export-meshes", tmp_path / "m"
    )
    assert len(out["exported_meshes"]) == 11
    assert all(Path(p).stat().st_size > 0 for p in out["exported_meshes"])


def test_data_dir_from_environment(cli, tmp_path: Path) -> None:
    result = cli("gen-cores", "--preset", "tiny", "--json", env={"ROBONINJA_DATA": str(tmp_path / "env")})
    assert result.exit_code == 0, result.output
    assert Store(tmp_path / "env").versions("cores") == [1]


def test_data_ls_show_lineage(cli, tiny_store: Store, tmp_path: Path) -> None:
    d = tiny_store.root
    rows = cli.json("data", "ls", "--data-dir", d)
    assert [r["ref"] for r in rows] == ["cores@v1"] and rows[0]["size_bytes"] > 0
    shown = cli.json("data", "show", "cores@latest", "--data-dir", d, "--plot", tmp_path / "c.png")
    assert shown["arrays"]["image/mask"]["shape"] == [11, 32, 32]
    assert shown["attrs"]["schema"]["name"] == "roboninja.cores"
    assert (tmp_path / "c.png").read_bytes()[:4] == b"\x89PNG"
    tree = cli.json("data", "lineage", "cores@v1", "--data-dir", d)
    assert tree["ref"] == "cores@v1" and tree["parents"] == []
    for args in (
        ["data", "ls"],
        ["data", "show", "cores@v1"],
        ["data", "lineage", "cores@v1"],
        ["data", "verify"],
    ):
        result = cli(*args, "--data-dir", d)
        assert result.exit_code == 0 and "cores@v1" in result.stdout


def test_verify_passes_then_fails_loudly_on_a_changed_byte(cli, tmp_path: Path) -> None:
    d = tmp_path / "d"
    cli.json("gen-cores", "--preset", "tiny", "--data-dir", d)
    assert cli.json("data", "verify", "--data-dir", d)["ok"] is True
    chunk = d / "cores" / "v1" / "image" / "sdf" / "0.0.0"
    chunk.chmod(0o644)
    data = bytearray(chunk.read_bytes())
    data[-5] ^= 0x01
    chunk.write_bytes(bytes(data))
    result = cli("data", "verify", "--data-dir", d)
    assert result.exit_code == 2
    assert "image/sdf" in result.stderr and "mask" not in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1
    plot = cli("data", "show", "cores@v1", "--data-dir", d, "--plot", tmp_path / "x.png")
    assert plot.exit_code in (0, 2)  # a flipped bit may still decode; if not, a one-line error
    if plot.exit_code == 2:
        assert "data verify" in plot.stderr and "Traceback" not in plot.output


def one_line_error(result, *needles: str) -> None:
    assert result.exit_code == 2, result.output
    assert result.stdout == ""
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:"), result.stderr
    for needle in needles:
        assert needle in lines[0], lines[0]
    assert "Traceback" not in result.output


def test_bad_inputs_give_one_line_errors(cli, tiny_store: Store, tmp_path: Path) -> None:
    d = tiny_store.root
    one_line_error(cli("data", "show", "cores@v9", "--data-dir", d), "cores@v9", "no such version")
    one_line_error(cli("data", "show", "demos@latest", "--data-dir", d), "no 'demos' datasets")
    one_line_error(cli("data", "show", "cores@zz", "--data-dir", d), "bad dataset reference")
    one_line_error(cli("data", "ls", "--data-dir", tmp_path / "missing"), "does not exist")
    one_line_error(cli("data", "verify", "--data-dir", tmp_path / "missing"), "does not exist")
    one_line_error(cli("data", "show", "cores@v1", "--data-dir", d, "--plot", tmp_path / "x.jpg"), ".png")
    one_line_error(cli("gen-cores", "--n-train", "-3", "--data-dir", tmp_path / "x"), "n_train")
    one_line_error(cli("gen-cores", "--resolution", "3", "--data-dir", tmp_path / "x"), "resolution")


def test_foreign_and_old_stores_fail_in_one_line(cli, tmp_path: Path) -> None:
    import zarr

    d = tmp_path / "d"
    (d / "cores").mkdir(parents=True)
    zarr.open_group(str(d / "cores" / "v1"), mode="w", zarr_format=3)
    one_line_error(cli("data", "show", "cores@v1", "--data-dir", d), "foreign zarr")
    verify = cli("data", "verify", "--data-dir", d)
    assert verify.exit_code == 2 and "foreign zarr" in verify.stderr


def test_debug_flag_shows_the_traceback(cli, tmp_path: Path) -> None:
    result = cli("--debug", "data", "ls", "--data-dir", tmp_path / "missing")
    assert result.exit_code == 2 and "Traceback" in result.stderr


def test_import_cores_cli(cli, tmp_path: Path) -> None:
    good = tmp_path / "good.csv"
    good.write_text("x,y\n" + "\n".join(f"{x},{y}" for x, y in [(0.46, 0.05), (0.54, 0.05), (0.54, 0.13)]))
    mm = tmp_path / "mm.json"
    mm.write_text(json.dumps((np.array([[0.46, 0.05], [0.54, 0.05], [0.5, 0.13]]) * 500).tolist()))
    d = tmp_path / "d"
    out = cli.json("import-cores", good, "--data-dir", d, "--resolution", "16")
    assert out["ref"] == "cores@v1" and out["counts"] == {"custom/custom": 1}
    one_line_error(cli("import-cores", mm, "--data-dir", d), "mm.json", "outside the meat block")
    out = cli.json("import-cores", mm, "--units", "mm", "--data-dir", d)
    assert out["ref"] == "cores@v2"
    one_line_error(cli("import-cores", tmp_path / "nope.stl", "--data-dir", d), "nope.stl", "no such file")
    assert Store(d).versions("cores") == [1, 2]  # failed imports wrote nothing
    shown = cli("data", "show", "cores@v2", "--data-dir", d, "--plot", tmp_path / "custom.png")
    assert shown.exit_code == 0


def test_console_script_subprocess(tmp_path: Path) -> None:
    """The installed `roboninja` script runs end to end and its stdout is pure JSON."""
    exe = Path(sys.executable).with_name("roboninja")
    result = subprocess.run(
        [str(exe), "gen-cores", "--preset", "tiny", "--data-dir", str(tmp_path), "--json"],
        capture_output=True,
        text=True,
    )
    assert result.returncode == 0, result.stderr
    assert json.loads(result.stdout)["ref"] == "cores@v1"


def test_multi_value_energy_weight_is_expanded() -> None:
    """`--energy-weight 0 0.05 0.15` reads as three values, as in the paper's ablation."""
    from ninja_cli.cli import _expand_multi_value_options

    argv = ["optimize-demos", "--energy-weight", "0", "0.05", "0.15", "--json"]
    assert _expand_multi_value_options(argv) == [
        "optimize-demos",
        "--energy-weight",
        "0",
        "--energy-weight",
        "0.05",
        "--energy-weight",
        "0.15",
        "--json",
    ]
    assert _expand_multi_value_options(["gen-cores", "--seed", "3"]) == ["gen-cores", "--seed", "3"]


def test_the_app_itself_expands_multi_value_options(cli, tiny_store: Store) -> None:
    """In-process (typer's CliRunner) as from the console script: the second value is read as an
    energy weight, so the stage's own check names it; unexpanded, click would refuse it as an
    extra argument."""
    result = cli("optimize-demos", "--energy-weight", "0", "-1", "--data-dir", tiny_store.root)
    one_line_error(result, "non-negative", "-1.0")


def test_the_cli_imports_no_heavy_library_so_the_pi_can_run_sensor_serve() -> None:
    """The README installs the Pi with typer, rich and numpy only: the CLI must start without the rest."""
    import subprocess
    import sys

    heavy = ("torch", "taichi", "zarr", "shapely", "scipy", "trimesh", "matplotlib")
    code = f"import sys, ninja_cli.cli; print([m for m in {heavy!r} if m in sys.modules])"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"
