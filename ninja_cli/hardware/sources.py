"""Where the sensor server's raw samples come from: the HX711 on the Pi, a recorded trace, a
synthetic signal for demos and tests, or the digital twin's simulated knife force.

Every source yields raw ADC counts, as the HX711 does, so the client's tare, filter and threshold
are exercised the same way whatever feeds them.
"""

from __future__ import annotations

import importlib
import math
import random
import socket
import threading
import time
from pathlib import Path
from typing import Protocol, runtime_checkable

from ninja_cli.errors import ConfigError, NinjaError
from ninja_cli.hardware.protocol import Force, Link, ProtocolError

# JoyIT-hx711py: maintained by the board's vendor, pure Python on gpiozero (the Raspberry Pi OS
# GPIO library, lgpio underneath on Bookworm and later), so a plain pip install works on a Pi
# Zero 2 W; hx711-rpi-py needs a hand-built C++ library and has no 64-bit wheels.
HX711_MODULE = "JoyIT_hx711py.JoyIT_hx711py"
HX711_INSTALL = "pip install JoyIT-hx711py gpiozero lgpio"
_OFFSET_BINARY = 0x80_0000  # JoyIT's read() returns the 24 bits as offset binary
_ADC_MIN, _ADC_TOP = -(2**23), 2**23 - 1  # 24-bit two's complement; the top is the saturation (glitch) code
DEFAULT_REPLAY_RATE = 80.0  # Hz, the HX711's fast rate, for a trace without a `t` column
# A trace's times are seconds: beyond 1e10 a float no longer resolves a sample period, and a
# pause longer than an hour is no recording a replay should sleep through.
MAX_TRACE_T = 1e10
MAX_TRACE_GAP_S = 3600.0


class SourceError(NinjaError):
    """A sample source cannot be opened: missing library, unreadable trace, port in use."""


class EndOfSource(Exception):
    """A finite source (a replay without loop) has played its last sample: an end, not a failure."""


@runtime_checkable
class Source(Protocol):
    """What the server reads: `read()` blocks until the next raw sample at the source's own pace
    (None: no sample this time; EndOfSource: no more ever), `close()` releases it."""

    def read(self) -> int | None: ...

    def close(self) -> None: ...


class HX711Source:
    """The load cell itself, through the HX711 on BCM GPIO `data_pin` (DOUT) and `clock_pin` (SCK).

    The library is imported here, not at module load, so everything else runs on a laptop.
    """

    def __init__(self, data_pin: int = 23, clock_pin: int = 24, ready_timeout_s: float = 0.5) -> None:
        try:
            module = importlib.import_module(HX711_MODULE)
        except ImportError as e:
            raise SourceError(
                f"HX711 support is not installed ({e}); on the Pi run `{HX711_INSTALL}`"
            ) from None
        self.ready_timeout_s = ready_timeout_s
        self._closed = False
        try:
            self._hx = module.HX711(data_pin, clock_pin)
        except Exception as e:  # gpiozero raises its own types: pin in use, no pin factory, no access
            raise SourceError(
                f"cannot open the HX711 on GPIO {data_pin} (DOUT) / {clock_pin} (SCK): {type(e).__name__}: {e}"
            ) from None

    def read(self) -> int | None:
        # Wait for DOUT low (conversion ready) with short sleeps rather than the library's busy
        # loop: it leaves the Pi Zero's CPU to the network and lets close() end a read.
        deadline = time.monotonic() + self.ready_timeout_s
        while self._hx.DOUT.is_active:
            if self._closed or time.monotonic() > deadline:
                return None
            time.sleep(0.0005)
        return int(self._hx.read()) - _OFFSET_BINARY

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._hx.power_down()
        for device in (self._hx.DOUT, self._hx.PD_SCK):
            device.close()


def _number(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise ValueError(text)
    return value


def read_trace(path: Path) -> tuple[list[float] | None, list[int]]:
    """Parse a trace CSV (`t,value` or `value`, header optional): times (None without `t`), counts."""
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise SourceError(f"{path}: no such file") from None
    except UnicodeDecodeError:
        raise SourceError(f"{path}: not a text CSV file") from None
    except OSError as e:
        raise SourceError(f"{path}: cannot read it ({e.strerror})") from None
    rows = [(n, line.strip()) for n, line in enumerate(text.splitlines(), start=1) if line.strip()]
    if not rows:
        raise SourceError(f"{path}: empty trace (expected a `t,value` or `value` CSV)")
    first_no, first = rows[0]
    header = [f.strip().lower() for f in first.split(",")]
    if header in (["t", "value"], ["value"]):
        columns, rows = len(header), rows[1:]
    else:
        try:
            [_number(f) for f in header]
        except ValueError:
            raise SourceError(
                f"{path} line {first_no}: expected a header `t,value` or `value`, got {first!r}"
            ) from None
        if len(header) not in (1, 2):
            raise SourceError(f"{path} line {first_no}: expected 1 (value) or 2 (t,value) fields")
        columns = len(header)
    times: list[float] = []
    values: list[int] = []
    for n, line in rows:
        fields = [f.strip() for f in line.split(",")]
        if len(fields) != columns:
            raise SourceError(f"{path} line {n}: expected {columns} field(s), got {len(fields)}: {line!r}")
        try:
            numbers = [_number(f) for f in fields]
        except ValueError:
            raise SourceError(f"{path} line {n}: not a number: {line!r}") from None
        if columns == 2:
            t = numbers[0]
            if abs(t) > MAX_TRACE_T:
                raise SourceError(f"{path} line {n}: t = {t:.10g} s is beyond ±{MAX_TRACE_T:g} s")
            if times and t < times[-1]:
                raise SourceError(f"{path} line {n}: t goes backwards ({t:g} after {times[-1]:g})")
            if times and t - times[-1] > MAX_TRACE_GAP_S:
                raise SourceError(
                    f"{path} line {n}: t jumps {t - times[-1]:g} s after the previous sample "
                    f"(more than {MAX_TRACE_GAP_S:g} s)"
                )
            times.append(t)
        value = numbers[-1]
        if not _ADC_MIN <= value <= _ADC_TOP:
            raise SourceError(
                f"{path} line {n}: value {value:.10g} is outside the HX711's 24-bit range "
                f"[{_ADC_MIN}, {_ADC_TOP}]"
            )
        values.append(round(value))
    if not values:
        raise SourceError(f"{path}: no samples after the header")
    return (times if columns == 2 else None), values


class ReplaySource:
    """A recorded trace, played at its recorded timing (or at `rate` Hz), once or in a loop:
    calibration and controller runs can be repeated on the same data without the robot."""

    def __init__(self, path: Path | str, rate: float | None = None, loop: bool = False) -> None:
        if rate is not None and not (math.isfinite(rate) and rate > 0):
            raise ConfigError(f"replay rate must be > 0 Hz, got {rate}")
        self.path = Path(path)
        times, self._values = read_trace(self.path)
        n = len(self._values)
        if rate is not None or times is None:
            step = 1.0 / (rate or DEFAULT_REPLAY_RATE)
            times = [i * step for i in range(n)]
        self._times = [t - times[0] for t in times]
        duration = self._times[-1]
        self._lap_s = duration + (duration / (n - 1) if n > 1 and duration > 0 else 1.0 / DEFAULT_REPLAY_RATE)
        self.loop = loop
        self._i = 0
        self._offset = 0.0
        self._start: float | None = None
        self._closed = threading.Event()

    def __len__(self) -> int:
        return len(self._values)

    def read(self) -> int | None:
        if self._start is None:
            self._start = time.monotonic()
        if self._i == len(self._values):
            if not self.loop:
                raise EndOfSource(str(self.path))
            self._i = 0
            self._offset += self._lap_s
        delay = self._start + self._offset + self._times[self._i] - time.monotonic()
        if delay > 0 and self._closed.wait(delay):
            return None
        self._i += 1
        return self._values[self._i - 1]

    def close(self) -> None:
        self._closed.set()


class SyntheticSource:
    """Air-level noise plus a half-sine contact bump every `contact_every_s` (the first one at
    t = contact_every_s, so a client's tare sees air), for demos and tests without hardware.

    `contact_level` is the bump's peak above `zero`, in counts (a real knife on the core reads
    ~1.3 M raw against ~0.55 M in air: ~750 k).
    """

    def __init__(
        self,
        rate: float = 80.0,
        zero: int = 550_000,
        noise: float = 2_000.0,
        contact_every_s: float = 2.0,
        contact_s: float = 0.3,
        contact_level: float = 900_000.0,
        seed: int = 0,
    ) -> None:
        if not (math.isfinite(rate) and rate > 0):
            raise ConfigError(f"synthetic rate must be > 0 Hz, got {rate}")
        if not (math.isfinite(noise) and noise >= 0):
            raise ConfigError(f"synthetic noise must be >= 0 counts, got {noise}")
        if not (math.isfinite(contact_every_s) and contact_every_s > 0):
            raise ConfigError(f"contact_every_s must be > 0, got {contact_every_s}")
        if not 0 <= contact_s < contact_every_s:
            raise ConfigError(f"contact_s must be in [0, contact_every_s), got {contact_s}")
        self.rate, self.zero, self.noise = rate, zero, noise
        self.contact_every_s, self.contact_s, self.contact_level = contact_every_s, contact_s, contact_level
        self._rng = random.Random(seed)
        self._n = 0
        self._start: float | None = None
        self._closed = threading.Event()

    def level(self, t: float) -> float:
        """The noise-free signal at `t` seconds after the first read."""
        if self.contact_s > 0 and t >= self.contact_every_s:
            phase = t % self.contact_every_s
            if phase < self.contact_s:
                return self.zero + self.contact_level * math.sin(math.pi * phase / self.contact_s)
        return float(self.zero)

    def read(self) -> int | None:
        if self._start is None:
            self._start = time.monotonic()
        t = self._n / self.rate
        delay = self._start + t - time.monotonic()
        if delay > 0 and self._closed.wait(delay):
            return None
        self._n += 1
        return round(self.level(t) + self._rng.gauss(0.0, self.noise))

    def close(self) -> None:
        self._closed.set()


class TwinSource:
    """The digital twin's load cell: FORCE messages (newtons) from the twin's world arrive on a
    loopback UDP port, and each read returns `zero + counts_per_newton * latest force`, clamped to
    the HX711's 24-bit range, so the real client stack runs unchanged against the simulation.

    Reads do not block: the server's rate paces them. The latest force holds until the next one
    (zero before the first). FORCEs are signed with the link's key, as samples are: anything
    unauthentic is counted as rejected, and a FORCE older than the latest (a late or resent one
    from the same world, or one from an earlier world) as stale. A new session stamped after the
    latest FORCE is the next deploy's world: its numbering starts again.
    """

    def __init__(
        self,
        port: int,
        key: bytes,
        zero: int = 550_000,
        counts_per_newton: float = 50_000.0,
        host: str = "127.0.0.1",
    ) -> None:
        if not math.isfinite(counts_per_newton):
            raise ConfigError(f"counts_per_newton must be finite, got {counts_per_newton}")
        self.zero, self.counts_per_newton = zero, counts_per_newton
        self.forces = 0
        self.rejected = 0
        self.stale = 0
        self.force: float | None = None
        self._link = Link(key)
        self._session: bytes | None = None
        self._force_seq = -1
        self._stamp = -math.inf
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._sock.bind((host, port))
        except OSError as e:
            self._sock.close()
            raise SourceError(
                f"cannot bind the twin's force input UDP {host}:{port} ({e.strerror})"
            ) from None
        self._sock.setblocking(False)

    @property
    def address(self) -> tuple[str, int]:
        """Where the twin's world sends FORCE messages (the real port when bound to port 0)."""
        return self._sock.getsockname()

    def _drain(self) -> None:
        while True:
            try:
                data = self._sock.recv(64)
            except OSError:  # BlockingIOError: nothing more now; anything else: closed
                return
            try:
                message = self._link.decode(data)
            except ProtocolError:
                self.rejected += 1
                continue
            if not isinstance(message, Force):
                self.rejected += 1
            elif (
                message.seq <= self._force_seq
                if message.session == self._session
                else message.timestamp <= self._stamp
            ):
                self.stale += 1
            else:
                self._session, self._force_seq = message.session, message.seq
                self._stamp, self.force = message.timestamp, message.force
                self.forces += 1

    def read(self) -> int | None:
        self._drain()
        if self.force is None:
            return self.zero
        counts = self.zero + self.counts_per_newton * self.force
        return round(min(max(counts, _ADC_MIN), _ADC_TOP - 1))

    def close(self) -> None:
        self._sock.close()
