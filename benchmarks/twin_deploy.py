"""The digital twin against `evaluate`: the same models and cores, cut once through the whole
deploy path (a separate `sensor serve --source twin` process, UDP, the client's tare, filter,
threshold and watchdog, the controller process) and once in the geometric env.

Prints both completions, cut masses and collision ratios (the bar: completion within ±0.1),
and, from the committed run, the sensor path's latency (server timestamp → client receipt, on
loopback), the moves' stop latency (collision flag → servoStop) and the control loop's jitter.

    python benchmarks/twin_deploy.py --data-dir data --split eval
"""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import zarr

ROBONINJA = str(Path(sys.executable).with_name("roboninja"))


def _json(args: list[str]) -> dict:
    done = subprocess.run([ROBONINJA, *args, "--json"], capture_output=True, text=True)
    if done.returncode != 0:
        sys.exit(f"{' '.join(args[:3])} failed: {done.stderr.strip()[-500:]}")
    return json.loads(done.stdout)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data-dir", type=Path, default=Path("data"))
    parser.add_argument("--split", default="eval")
    parser.add_argument("--method", default="roboninja")
    args = parser.parse_args()
    data = ["--data-dir", str(args.data_dir)]
    with tempfile.TemporaryDirectory() as tmp:
        key = str(Path(tmp) / "sensor.key")
        _json(["sensor", "keygen", "--out", key])
        server = subprocess.Popen(
            [ROBONINJA, "sensor", "serve", "--source", "twin", "--host", "127.0.0.1", "--key-file", key],
            stderr=subprocess.DEVNULL,
        )
        try:
            time.sleep(1.0)
            t0 = time.perf_counter()
            deploy = ["deploy", "--robot", "sim", "--split", args.split, "--method", args.method]
            twin = _json([*deploy, "--sensor-key-file", key, *data])
            twin_s = time.perf_counter() - t0
        finally:
            server.send_signal(signal.SIGTERM)
            server.wait(10)
    t0 = time.perf_counter()
    evaluation = _json(
        ["evaluate", "--env", "geometric", "--methods", args.method, "--split", args.split, *data]
    )
    eval_s = time.perf_counter() - t0
    ref = evaluation["table"][args.method][args.split]
    print(f"{args.method} on the {args.split} cores ({len(twin['cuts'])} cuts)")
    print(f"{'':>22} {'completion':>10} {'cut mass':>9} {'collision':>9} {'seconds':>8}")
    print(
        f"{'twin (' + twin['ref'] + ')':>22} {twin['completion']:>10.3f} {twin['cut_mass']:>9.3f} {twin['collisions']:>9.4f} {twin_s:>8.0f}"
    )
    print(
        f"{'evaluate, geometric':>22} {ref['completion']:>10.3f} {ref['cut_mass']:>9.3f} {ref['collision_ratio']:>9.4f} {eval_s:>8.0f}"
    )
    gap = abs(twin["completion"] - ref["completion"])
    print(f"completion gap {gap:.3f} (bar ≤ 0.1): {'met' if gap <= 0.1 + 1e-9 else 'MISSED'}")
    version = twin["ref"].split("@v")[1]
    g = zarr.open_group(str(args.data_dir / "runs" / f"v{version}"), mode="r")
    latency = (g["sensor/t_recv"][:] - g["sensor/t_sent"][:]) * 1e3
    print(
        f"sensor path, server timestamp → client: median {np.median(latency):.3f} ms, "
        f"p99 {np.percentile(latency, 99):.3f}, max {latency.max():.2f} ({len(latency)} samples)"
    )
    stops = [
        float(d.split("servoStop ")[1].split(" ms")[0])
        for cut in g.attrs["events"]
        for _, k, d in cut
        if k == "collision"
    ]
    if stops:
        print(
            f"collision flag → servoStop: median {np.median(stops):.1f} ms, max {max(stops):.1f} ({len(stops)} collisions)"
        )
    period = g["tick/period"][:] * 1e3
    period = period[np.isfinite(period)]
    nominal = 1e3 / (125.0 if g.attrs["config"]["robot"]["model"] == "cb3" else 500.0)
    print(
        f"control loop: period mean {period.mean():.3f} ms, std {period.std():.3f}, p99 {np.percentile(period, 99):.2f}, "
        f"max {period.max():.1f} (nominal {nominal:.1f}; p99/nominal {np.percentile(period, 99) / nominal:.2f})"
    )


if __name__ == "__main__":
    main()
