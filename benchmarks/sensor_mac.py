"""What authenticating the sensor link costs: the MAC per packet, and the stop latency when the
server dies.

    python benchmarks/sensor_mac.py [--packets 100000] [--kills 25]

1. Per packet: signing a SAMPLE (the server's work) and checking and parsing it (the client's),
   against protocol 1's unauthenticated encode and decode (its checks and message objects, no
   nonce and no tag) timed in the same run. The fraction of one core is that cost at the HX711's 80 Hz.
2. Stop latency: a signed server at 80 Hz in its own process, as on the Pi, killed (SIGKILL) at
   a random moment while a client with the default 200 ms watchdog listens: kill → `fault_time`,
   over `--kills` kills. The reference, from the same kills: the client's last sample → its
   fault, the watchdog's own delay. The bar: kill → fault ≤ 300 ms.
"""

from __future__ import annotations

import argparse
import math
import os
import random
import signal
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from ninja_cli.hardware.protocol import Link, MessageType, Sample, write_key
from ninja_cli.hardware.sensor import SensorClient, SensorConfig

RATE_HZ = 80.0
STOP_BAR_S = 0.3

SERVER = """
import sys
from ninja_cli.hardware.protocol import read_key
from ninja_cli.hardware.server import SensorServer
from ninja_cli.hardware.sources import SyntheticSource
server = SensorServer(SyntheticSource(rate=80.0, contact_s=0), read_key(sys.argv[1]), port=0, rate=80.0,
                      host="127.0.0.1")
print(server.address[1], flush=True)
server.serve_forever()
"""

# Protocol 1's SAMPLE, encoded and decoded as that version's `protocol` module did (the same checks,
# the same message objects), without the session nonce and the tag.
_V1_HEADER, _V1_SAMPLE = struct.Struct("<4sBB"), struct.Struct("<Qdq")


def _v1_encode(seq: int, t: float, value: int) -> bytes:
    if not (0 <= seq <= 2**64 - 1 and math.isfinite(t) and -(2**63) <= value <= 2**63 - 1):
        raise ValueError("out of range")
    return _V1_HEADER.pack(b"RNJS", 1, MessageType.SAMPLE) + _V1_SAMPLE.pack(seq, t, value)


def _v1_decode(data: bytes) -> Sample:
    if len(data) < _V1_HEADER.size:
        raise ValueError("short")
    magic, version, kind = _V1_HEADER.unpack_from(data)
    if magic != b"RNJS" or version != 1:
        raise ValueError("header")
    kind = MessageType(kind)
    if len(data) != _V1_HEADER.size + _V1_SAMPLE.size:
        raise ValueError("length")
    seq, t, value = _V1_SAMPLE.unpack_from(data, _V1_HEADER.size)
    if not math.isfinite(t):
        raise ValueError("non-finite")
    return Sample(b"", seq, t, value)


def per_packet_us(packets: int) -> dict[str, float]:
    """Median over 5 rounds of µs per packet: v2 sign, v2 check+parse, and the v1 reference."""
    link = Link(os.urandom(32))
    now = time.time()

    def timed(fn) -> float:
        rounds = []
        for _ in range(5):
            t0 = time.perf_counter()
            fn()
            rounds.append((time.perf_counter() - t0) / packets * 1e6)
        return float(np.median(rounds))

    signed = [link.sample(i, now, 550_000 + i % 997) for i in range(packets)]
    plain = [_v1_encode(i, now, 550_000 + i % 997) for i in range(packets)]
    return {
        "v2_encode": timed(lambda: [link.sample(i, now, 550_000) for i in range(packets)]),
        "v2_decode": timed(lambda: [link.decode(d) for d in signed]),
        "v1_encode": timed(lambda: [_v1_encode(i, now, 550_000) for i in range(packets)]),
        "v1_decode": timed(lambda: [_v1_decode(d) for d in plain]),
    }


def stop_latencies(kills: int, key_file: Path) -> tuple[np.ndarray, np.ndarray]:
    """Per kill: (kill → fault, last sample → fault) in seconds."""
    rng = random.Random(0)
    to_fault, silent = [], []
    for _ in range(kills):
        proc = subprocess.Popen(
            [sys.executable, "-c", SERVER, str(key_file)], stdout=subprocess.PIPE, text=True
        )
        try:
            port = int(proc.stdout.readline())
            client = SensorClient(SensorConfig(port=port, key_file=str(key_file), connect_timeout_s=5.0))
            with client:
                time.sleep(rng.uniform(0.3, 0.6))
                t_kill = time.time()
                proc.send_signal(signal.SIGKILL)
                if not client.fault.wait(2.0):
                    raise RuntimeError("no fault within 2 s of the kill")
                last = client.drain()["t_recv"][-1]
                to_fault.append(client.fault_time - t_kill)
                silent.append(client.fault_time - last)
        finally:
            proc.kill()
            proc.wait(5)
    return np.array(to_fault), np.array(silent)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--packets", type=int, default=100_000)
    parser.add_argument("--kills", type=int, default=25)
    args = parser.parse_args()
    us = per_packet_us(args.packets)
    v2, v1 = us["v2_encode"] + us["v2_decode"], us["v1_encode"] + us["v1_decode"]
    print(f"per SAMPLE packet ({args.packets} packets, median of 5 rounds):")
    print(
        f"  protocol 2 (BLAKE2b-128 tag): sign {us['v2_encode']:.2f} µs, check+parse {us['v2_decode']:.2f} µs"
    )
    print(
        f"  protocol 1 reference (no tag): encode {us['v1_encode']:.2f} µs, decode {us['v1_decode']:.2f} µs"
    )
    print(f"  encode+decode: {v2:.2f} µs against {v1:.2f} µs (ratio {v2 / v1:.2f}, +{v2 - v1:.2f} µs)")
    print(
        f"  at {RATE_HZ:g} Hz: {us['v2_encode'] * RATE_HZ / 1e4:.4f}% of one core for the server, "
        f"{us['v2_decode'] * RATE_HZ / 1e4:.4f}% for the client"
    )
    with tempfile.TemporaryDirectory() as tmp:
        key_file = Path(tmp) / "sensor.key"
        write_key(key_file)
        to_fault, silent = stop_latencies(args.kills, key_file)
    ms = to_fault * 1e3
    verdict = "meets" if to_fault.max() <= STOP_BAR_S else "MISSES"
    print(f"stop latency, server SIGKILLed at 80 Hz, watchdog 200 ms ({len(ms)} kills):")
    print(f"  kill -> fault: min {ms.min():.0f} ms, median {np.median(ms):.0f} ms, max {ms.max():.0f} ms")
    print(f"  {verdict} the bar (max <= {STOP_BAR_S * 1e3:.0f} ms)")
    ref = silent * 1e3
    print(
        f"  reference, last sample -> fault: min {ref.min():.0f}, median {np.median(ref):.0f}, max {ref.max():.0f} ms"
    )
    print(
        f"  ratio (median kill -> fault / median last sample -> fault): {np.median(ms) / np.median(ref):.2f}"
    )


if __name__ == "__main__":
    main()
