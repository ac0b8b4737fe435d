"""`roboninja sensor …`: serve the knife's load cell over UDP, watch it live, calibrate the threshold,
and make the key that authenticates the link.

Examples:
    roboninja sensor keygen                                  # on the workstation; copy the file to the Pi
    roboninja sensor serve --key-file ~/sensor.key           # on the Pi: the HX711 on GPIO 23/24
    roboninja sensor serve --source synthetic --host 127.0.0.1
    roboninja sensor listen --host raspberrypi.local --seconds 10
    roboninja sensor calibrate --host raspberrypi.local --out calibration.json
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from datetime import datetime, timezone
from enum import Enum
from pathlib import Path
from typing import Annotated

import typer
from rich.live import Live
from rich.table import Table
from rich.text import Text

from ninja_cli.cli.console import emit_json, err, fail, out, progress_bars, user_errors
from ninja_cli.errors import ConfigError, NinjaError
from ninja_cli.hardware.protocol import DEFAULT_PORT, default_key_path, read_key, write_key
from ninja_cli.hardware.sensor import (
    THRESHOLD_RULE,
    SensorClient,
    SensorConfig,
    SensorError,
    SensorStats,
    phase_stats,
    recommend_threshold,
)

app = typer.Typer(
    help="The knife's load cell: stream it from the Pi over UDP, watch it live, calibrate the threshold.",
    no_args_is_help=True,
)

DEFAULT_TWIN_PORT = DEFAULT_PORT + 1
PHASES = {
    "air": "hold the knife in the air, touching nothing",
    "flesh": "cut through the soft material, keeping the knife moving in it",
    "core": "press the knife on the rigid core",
}


class SourceKind(str, Enum):
    hx711 = "hx711"
    replay = "replay"
    synthetic = "synthetic"
    twin = "twin"


ClientHost = Annotated[str, typer.Option("--host", help="The sensor server's address (the Pi's IP or name).")]
Port = Annotated[int, typer.Option("--port", help="The sensor server's UDP port.")]
CountsPerNewton = Annotated[
    float | None,
    typer.Option(
        "--counts-per-newton", help="Show the signal in newtons (raw counts per N). Default: counts."
    ),
]
JsonOut = Annotated[bool, typer.Option("--json", help="Print machine-readable JSON on stdout.")]
KeyFile = Annotated[
    Path | None,
    typer.Option(
        "--key-file",
        help="The link's shared key, from `roboninja sensor keygen`. "
        "Default: $XDG_CONFIG_HOME/roboninja/sensor.key, else ~/.config/roboninja/sensor.key.",
    ),
]


def _positive(option: str, value: float) -> None:
    if not (math.isfinite(value) and value > 0):
        raise ConfigError(f"{option} must be > 0, got {value}")


def _open_source(
    source: SourceKind,
    rate: float,
    gpio_data: int,
    gpio_clock: int,
    file: Path | None,
    loop: bool,
    twin_port: int,
    counts_per_newton: float,
    zero: int,
    key: bytes,
):
    from ninja_cli.hardware import sources

    if source is SourceKind.hx711:
        return sources.HX711Source(gpio_data, gpio_clock)
    if source is SourceKind.replay:
        if file is None:
            raise ConfigError("--source replay needs --file TRACE.csv (columns t,value or value)")
        return sources.ReplaySource(file, loop=loop)
    if source is SourceKind.synthetic:
        return sources.SyntheticSource(rate=rate, zero=zero)
    if not 0 <= twin_port <= 65535:
        raise ConfigError(f"--twin-port must be in 0..65535, got {twin_port}")
    return sources.TwinSource(twin_port, key, zero=zero, counts_per_newton=counts_per_newton)


@app.command("keygen")
def keygen(
    out_file: Annotated[
        Path | None,
        typer.Option("--out", help="Where to write the key. Default: the path --key-file defaults to."),
    ] = None,
    force: Annotated[bool, typer.Option("--force", help="Replace an existing key file.")] = False,
    json_out: JsonOut = False,
) -> None:
    """Write a new random 32-byte key (hex, mode 0600) that authenticates the sensor link.

    The Pi's server and every client (listen, calibrate, deploy) need the same key: copy the file
    to the Pi and name it with `sensor serve --key-file`.
    Example: roboninja sensor keygen && scp ~/.config/roboninja/sensor.key pi@raspberrypi.local:
    """
    path = out_file if out_file is not None else default_key_path()
    with user_errors():
        write_key(path, force=force)
    if json_out:
        emit_json({"key_file": str(path)})
        return
    err.print(
        f"wrote a new sensor key to {path} (readable by you only); copy it to the Pi and pass it to "
        "`sensor serve --key-file`",
        soft_wrap=True,
        highlight=False,
        markup=False,
    )


@app.command("serve")
def serve(
    source: Annotated[
        SourceKind,
        typer.Option(
            help="hx711 (the load cell, on the Pi), replay (a recorded CSV), synthetic (noise and "
            "contact bumps) or twin (the digital twin's simulated force)."
        ),
    ] = SourceKind.hx711,
    port: Annotated[
        int, typer.Option(help="UDP port to serve on (0: any free one, printed).")
    ] = DEFAULT_PORT,
    host: Annotated[
        str, typer.Option(help="Address to bind: 0.0.0.0 (every interface) or 127.0.0.1 (this machine).")
    ] = "0.0.0.0",
    rate: Annotated[
        float, typer.Option(help="Samples per second, at most (the HX711 gives 10 or 80).")
    ] = 80.0,
    gpio_data: Annotated[int, typer.Option(help="BCM GPIO of the HX711's DOUT (hx711).")] = 23,
    gpio_clock: Annotated[int, typer.Option(help="BCM GPIO of the HX711's SCK (hx711).")] = 24,
    file: Annotated[
        Path | None,
        typer.Option(help="Trace CSV to play, columns t,value (seconds, counts) or value (replay)."),
    ] = None,
    loop: Annotated[bool, typer.Option(help="Play the trace again and again (replay).")] = False,
    twin_port: Annotated[
        int, typer.Option(help="Loopback UDP port where the twin's world sends FORCE messages (twin).")
    ] = DEFAULT_TWIN_PORT,
    counts_per_newton: Annotated[
        float, typer.Option(help="Raw counts per newton of the simulated load cell (twin).")
    ] = 50_000.0,
    zero: Annotated[int, typer.Option(help="Raw counts with no load (twin, synthetic).")] = 550_000,
    key_file: KeyFile = None,
) -> None:
    """Stream raw load-cell samples to every registered client until Ctrl-C or SIGTERM.

    Runs on the Pi for the real HX711, or anywhere for replay, synthetic and twin sources. Every
    datagram is signed with the key of --key-file, and clients must hold the same key.
    Example: roboninja sensor serve --source synthetic --host 127.0.0.1
    """
    from ninja_cli.hardware.server import SensorServer

    with user_errors():
        _positive("--rate", rate)
        key = read_key(key_file)
        src = _open_source(
            source, rate, gpio_data, gpio_clock, file, loop, twin_port, counts_per_newton, zero, key
        )
        try:
            server = SensorServer(src, key, port=port, rate=rate, host=host)
        except NinjaError:
            src.close()
            raise
        bound_host, bound_port = server.address
        twin = ""
        if source is SourceKind.twin:
            twin_host, twin_bound = src.address
            twin = f", FORCE input on udp {twin_host}:{twin_bound}"
        err.print(
            f"serving {source.value} samples at up to {rate:g} Hz on udp {bound_host}:{bound_port}{twin}; "
            "Ctrl-C stops",
            soft_wrap=True,
            highlight=False,
            markup=False,
        )
        server.serve_forever()
    stats = server.stats()
    twin = ""
    if source is SourceKind.twin:
        twin = f"; FORCE input: {src.forces} taken, {src.rejected} rejected, {src.stale} stale"
    err.print(
        f"stopped: {stats.sent} samples sent, {stats.glitches} glitch codes dropped, "
        f"{stats.rejected} datagrams rejected (bad MAC or malformed), {stats.replayed} replayed{twin}",
        soft_wrap=True,
        highlight=False,
    )


def _unit(counts_per_newton: float | None) -> str:
    return "N" if counts_per_newton is not None else "counts"


def _fmt(value: float | None, counts_per_newton: float | None) -> str:
    if value is None:
        return "-"
    return f"{value:+,.3f}" if counts_per_newton is not None else f"{value:+,.0f}"


def _readout(stats: SensorStats, client: SensorClient, collisions: int) -> Text:
    """Two short lines: the signal and the flags, then the link's counters."""
    cpn = client.config.counts_per_newton
    line = Text()
    line.append(f"value {_fmt(stats.value, cpn)} {_unit(cpn)}  ", style="bold")
    if client.collision.is_set():
        line.append("COLLISION", style="bold red")
    else:
        line.append("no collision", style="green")
    line.append(f" ({collisions} so far)")
    if client.fault.is_set():
        line.append(f"  FAULT: {client.fault_reason}", style="bold red")
    line.append(
        f"\nrate {stats.rate_hz:.1f} Hz  received {stats.received}  dropped {stats.dropped}  "
        f"reordered {stats.reordered}  replayed {stats.replayed}  rejected {stats.rejected}"
    )
    return line


def _connect(
    host: str, port: int, threshold: float, counts_per_newton: float | None, key_file: Path | None
) -> SensorClient:
    config = SensorConfig(
        host=host,
        port=port,
        threshold=threshold,
        counts_per_newton=counts_per_newton,
        key_file=None if key_file is None else str(key_file),
    )
    client = SensorClient(config)
    # A transient spinner, not a line: a failure to connect must stay a one-line error.
    with err.status(f"connecting to {host}:{port}; the first {config.tare_samples} samples set the zero…"):
        client.start()
    return client


@app.command("listen")
def listen(
    host: ClientHost = "127.0.0.1",
    port: Port = DEFAULT_PORT,
    seconds: Annotated[
        float | None, typer.Option(help="Stop after this many seconds. Default: Ctrl-C.")
    ] = None,
    threshold: Annotated[
        float, typer.Option(help="Collision threshold on the tared, filtered signal (counts, or N).")
    ] = SensorConfig.threshold,
    counts_per_newton: CountsPerNewton = None,
    key_file: KeyFile = None,
    json_out: JsonOut = False,
) -> None:
    """Watch the load cell live: tared value, rate, losses and the collision flag.

    The flag re-arms once the signal falls below half the threshold, and collisions are counted.
    A fault (the sensor went silent, or stuck) is reported, and the command then exits 2.
    Example: roboninja sensor listen --host raspberrypi.local --seconds 10 --json
    """
    with user_errors():
        if seconds is not None:
            _positive("--seconds", seconds)
        client = _connect(host, port, threshold, counts_per_newton, key_file)
    collisions = 0

    def on_event(kind: str) -> None:
        nonlocal collisions
        if kind == "collision":
            collisions += 1

    client.on_event = on_event
    client.armed = True
    t0 = time.monotonic()
    end = math.inf if seconds is None else t0 + seconds
    with client:
        try:
            with Live(console=err, refresh_per_second=10, transient=True) as live:
                while (now := time.monotonic()) < end:
                    time.sleep(min(0.1, end - now))
                    stats = client.stats()
                    if client.collision.is_set() and stats.value is not None and stats.value < threshold / 2:
                        client.rearm()
                    live.update(_readout(stats, client, collisions))
        except KeyboardInterrupt:
            pass
        stats = client.stats()
    result = {
        "host": host,
        "port": port,
        "seconds": round(time.monotonic() - t0, 3),
        "threshold": threshold,
        "unit": _unit(counts_per_newton),
        **dataclasses.asdict(stats),
        "collisions": collisions,
        "fault": client.fault_reason,
    }
    if json_out:
        emit_json(result)
    else:
        out.print(_readout(stats, client, collisions))
    if client.fault_reason is not None:
        fail(f"sensor fault: {client.fault_reason}")


def _parse_phases(phases: str) -> list[str]:
    names = [p.strip().lower() for p in phases.split(",") if p.strip()]
    for name in names:
        if name not in PHASES:
            raise ConfigError(f"--phases: unknown phase {name!r} (use {', '.join(PHASES)})")
    if len(set(names)) != len(names):
        raise ConfigError(f"--phases: a phase is named twice in {phases!r}")
    if "flesh" not in names or "core" not in names:
        raise ConfigError("--phases must include flesh and core: the threshold lies between them")
    return names


def _ask(yes: bool, what: str) -> None:
    if yes:
        err.print(f"now: {what}", highlight=False)
        return
    try:
        err.input(f"{what}, then press Enter ")
    except EOFError:
        raise NinjaError("no answer on stdin: set each phase up as asked, or pass --yes") from None


@app.command("calibrate")
def calibrate(
    host: ClientHost = "127.0.0.1",
    port: Port = DEFAULT_PORT,
    seconds: Annotated[float, typer.Option(help="Seconds recorded per phase.")] = 3.0,
    out_file: Annotated[Path, typer.Option("--out", help="Where to write the calibration JSON.")] = Path(
        "calibration.json"
    ),
    phases: Annotated[
        str,
        typer.Option(
            help="Phases to record, in order: air (knife in the air), flesh (cutting), core (on it)."
        ),
    ] = "air,flesh,core",
    counts_per_newton: CountsPerNewton = None,
    key_file: KeyFile = None,
    material: Annotated[
        str,
        typer.Option(
            help="What the flesh phase cuts (kinetic sand, avocado, …): thresholds differ per material."
        ),
    ] = "unnamed",
    yes: Annotated[
        bool, typer.Option("--yes", "-y", help="Do not wait for Enter before each phase.")
    ] = False,
    json_out: JsonOut = False,
) -> None:
    """Record each phase, print its statistics and recommend a collision threshold.

    The zero is taken first, knife in the air. The threshold is the midpoint of the flesh max and
    the core median; the command refuses when they overlap. It writes --out and prints the
    `threshold = …` line of the `sensor` table for the deploy config.
    Run it once per material (the paper set one threshold by hand for each).
    Example: roboninja sensor calibrate --host raspberrypi.local --material "kinetic sand"
    """
    with user_errors():
        names = _parse_phases(phases)
        _positive("--seconds", seconds)
        read_key(key_file)  # a missing key fails before the user is asked to set anything up
        _ask(yes, "hold the knife in the air, touching nothing, for the zero")
        client = _connect(host, port, SensorConfig.threshold, counts_per_newton, key_file)
        results = {}
        with client:
            for name in names:
                _ask(yes, PHASES[name])
                client.drain()
                with progress_bars() as bars:
                    t0, steps = time.monotonic(), max(1, round(seconds * 10))
                    for step in range(1, steps + 1):
                        time.sleep(max(0.0, t0 + step * seconds / steps - time.monotonic()))
                        bars(f"recording {name}", step, steps)
                if client.fault.is_set():
                    raise SensorError(f"the sensor stopped during the {name} phase ({client.fault_reason})")
                results[name] = phase_stats(client.drain()["value"])
        threshold = recommend_threshold(results["flesh"], results["core"])
        when = datetime.now(timezone.utc).isoformat(timespec="seconds")
        toml = f"[sensor]\nthreshold = {round(threshold, 3)!r}  # {material}, calibrated {when}"
        doc = {
            "created": when,
            "material": material,
            "host": host,
            "port": port,
            "seconds": seconds,
            "unit": _unit(counts_per_newton),
            "counts_per_newton": counts_per_newton,
            "zero": client.zero,
            "phases": {name: dataclasses.asdict(stats) for name, stats in results.items()},
            "threshold": threshold,
            "rule": THRESHOLD_RULE,
            "toml": toml,
        }
        try:
            out_file.write_text(json.dumps(doc, indent=2) + "\n")
        except OSError as e:
            raise NinjaError(f"--out {out_file}: cannot write it ({e.strerror})") from None
    if json_out:
        emit_json(doc | {"out": str(out_file)})
        return
    unit = doc["unit"]
    table = Table("phase", "samples", f"median ({unit})", "p5", "p95", "p99", "max", title="tared signal")
    for name, s in results.items():
        row = [_fmt(v, counts_per_newton) for v in (s.median, s.p5, s.p95, s.p99, s.max)]
        table.add_row(name, str(s.samples), *row)
    out.print(table)
    margin = (results["core"].median - results["flesh"].max) / 2
    out.print(
        f"recommended threshold {_fmt(threshold, counts_per_newton)} {unit}: the {THRESHOLD_RULE} "
        f"(± {_fmt(margin, counts_per_newton).lstrip('+')} to each); written to {out_file}",
        highlight=False,
    )
    out.print("paste into the deploy config:", highlight=False)
    typer.echo(toml)
