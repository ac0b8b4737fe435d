"""Sensor link latency on loopback: the server reading a sample (the SAMPLE's timestamp) → the
client's `collision` flag (`collision_time`), over many contact bumps, against a bare UDP
ping-pong (round trip / 2) between two processes measured in the same run.

    python benchmarks/sensor_latency.py [--bumps 200] [--rate 500] [--busy] [--switch-interval S]

The server (synthetic source, a bump every 0.1 s) runs in its own process, as on the Pi; the
client runs here with its main thread idle, as the controller's is between control steps. The
bar: ≤ 5 ms. `--busy` adds a thread spinning pure Python in the client's process: the receiver
then waits for the GIL, up to `sys.getswitchinterval()` (5 ms by default) per hand-over, which
`--switch-interval 0.001` (what a controller with busy threads should set) brings down. The median-of-3 filter's delay (one sample period: 12.5 ms at 80 Hz) is the
signal's, not the link's, and is not counted: the clock starts at the sample that raised the flag.
"""

from __future__ import annotations

import argparse
import contextlib
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from ninja_cli.hardware.protocol import write_key
from ninja_cli.hardware.sensor import SensorClient, SensorConfig

SERVER = """
import sys
from ninja_cli.hardware.protocol import read_key
from ninja_cli.hardware.server import SensorServer
from ninja_cli.hardware.sources import SyntheticSource
rate, key = float(sys.argv[1]), read_key(sys.argv[2])
source = SyntheticSource(rate=rate, contact_every_s=0.1, contact_s=0.04, contact_level=900_000)
server = SensorServer(source, key, port=0, rate=rate, host="127.0.0.1")
print(server.address[1], flush=True)
server.serve_forever()
"""

ECHO = """
import socket
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
s.bind(("127.0.0.1", 0))
print(s.getsockname()[1], flush=True)
while True:
    data, addr = s.recvfrom(64)
    if data == b"quit":
        break
    s.sendto(data, addr)
"""


def _spawn(code: str, *args: str) -> tuple[subprocess.Popen, int]:
    proc = subprocess.Popen([sys.executable, "-c", code, *args], stdout=subprocess.PIPE, text=True)
    return proc, int(proc.stdout.readline())


def ping_pong_one_way(n: int = 2000) -> np.ndarray:
    """Bare UDP round trips / 2 (seconds) to an echo process: the floor any UDP link pays."""
    proc, port = _spawn(ECHO)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.settimeout(2.0)
    try:
        times = []
        for i in range(n + 100):
            t0 = time.perf_counter()
            sock.sendto(b"ping%d" % i, ("127.0.0.1", port))
            sock.recv(64)
            if i >= 100:  # warm-up
                times.append((time.perf_counter() - t0) / 2)
        sock.sendto(b"quit", ("127.0.0.1", port))
        proc.wait(5)
        return np.array(times)
    finally:
        sock.close()
        if proc.poll() is None:
            proc.kill()


def collision_latencies(bumps: int, rate: float, key_file: Path) -> tuple[np.ndarray, dict]:
    """Seconds from the triggering sample's server timestamp to the client's collision_time."""
    proc, port = _spawn(SERVER, str(rate), str(key_file))
    config = SensorConfig(port=port, threshold=400_000.0, key_file=str(key_file))
    latencies = []
    try:
        with SensorClient(config) as client:
            client.drain()
            while len(latencies) < bumps:
                client.armed = True
                if not client.collision.wait(2.0):
                    raise RuntimeError("no collision within 2 s: is the synthetic server bumping?")
                log = client.drain()
                (i,) = np.flatnonzero(log["collision"])
                latencies.append(client.collision_time - log["t_sent"][i])
                client.armed = False
                while (value := client.stats().value) is not None and value > config.threshold / 2:
                    time.sleep(0.001)
                client.rearm()
            stats = client.stats()
    finally:
        proc.terminate()
        proc.wait(5)
    return np.array(latencies), {
        "dropped": stats.dropped,
        "rejected": stats.rejected,
        "rate_hz": stats.rate_hz,
    }


@contextlib.contextmanager
def busy_thread(enabled: bool) -> Iterator[None]:
    """A thread that never blocks, as a controller computing in pure Python would be."""
    stop = threading.Event()

    def spin() -> None:
        while not stop.is_set():
            sum(range(100))

    thread = threading.Thread(target=spin, daemon=True)
    if enabled:
        thread.start()
    try:
        yield
    finally:
        stop.set()
        if enabled:
            thread.join()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--bumps", type=int, default=200)
    parser.add_argument("--rate", type=float, default=500.0, help="samples/s (the HX711 gives 80)")
    parser.add_argument("--busy", action="store_true", help="a CPU-bound thread in the client's process")
    parser.add_argument("--switch-interval", type=float, help="sys.setswitchinterval for the client")
    args = parser.parse_args()
    if args.switch_interval is not None:
        sys.setswitchinterval(args.switch_interval)
    reference = ping_pong_one_way()
    with tempfile.TemporaryDirectory() as tmp, busy_thread(args.busy):
        key_file = Path(tmp) / "sensor.key"
        write_key(key_file)
        latency, link = collision_latencies(args.bumps, args.rate, key_file)
    ref_ms = 1e3 * float(np.median(reference))
    med, p99, worst = (
        1e3 * float(x) for x in (np.median(latency), np.percentile(latency, 99), latency.max())
    )
    verdict = "meets" if worst <= 5.0 else "MISSES"
    busy = f"a busy thread, switch interval {sys.getswitchinterval() * 1e3:g} ms" if args.busy else "idle"
    print(f"sensor latency on loopback: {len(latency)} bumps at {args.rate:g} Hz, server in its own process")
    print(f"  client process: {busy}")
    print(f"  sample read -> collision flag: median {med:.3f} ms, p99 {p99:.3f} ms, max {worst:.3f} ms")
    print(f"  {verdict} the bar (max <= 5 ms); link: {link['dropped']} dropped, {link['rejected']} rejected")
    print(f"  reference, bare UDP ping-pong round trip / 2: median {ref_ms:.3f} ms ({len(reference)} pings)")
    print(f"  ratio (median latency / reference): {med / ref_ms:.2f}")


if __name__ == "__main__":
    main()
