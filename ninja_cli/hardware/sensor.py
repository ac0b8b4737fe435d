"""The robot controller's view of the load cell: a UDP client that tares, filters and thresholds
the server's samples into a collision flag, with a watchdog that turns silence into a fault.

The authors' controller thresholded the absolute raw count with no tare and no filter, its
reorder check never fired, and a 1 s recv timeout was its only watchdog. Here the zero is the
median of the first samples, a short median (or mean) filter rejects single-sample spikes, every
datagram is checked and counted, and silence longer than `watchdog_s` raises `fault`. Samples
are processed in the receiver thread as they land, so a collision is flagged within milliseconds
of the server reading it.

What reaches the filter must come from the server, now: every datagram's MAC is checked
(`protocol`), and a sample is taken only if it is the newest of its server session. Within a
session an old seq is a replay or a late packet, never taken; a new session (a restarted server)
is taken only when stamped after the latest sample, so a packet resent from an earlier session
cannot switch the client back to it. A forger without the key can neither raise a collision nor
silence the link by a jump in seq; what it sends is counted as rejected, and when the watchdog
fires its reason says whether such packets, or replayed ones, came instead of samples.
"""

from __future__ import annotations

import contextlib
import itertools
import logging
import math
import socket
import statistics
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from types import TracebackType

import numpy as np

from ninja_cli.errors import ConfigError, NinjaError
from ninja_cli.hardware.protocol import (
    DEFAULT_PORT,
    Link,
    ProtocolError,
    Sample,
    default_key_path,
    read_key,
)

# REGISTER is re-sent this often while no sample comes: UDP may lose it, and a restarted server
# has forgotten its clients.
REGISTER_EVERY_S = 0.5
WATCHDOG_TICK_S = 0.005
RATE_WINDOW_S = 1.0
RECENT_SEQS = 4096  # how far back a late sample can still be told apart from a duplicate
LOG_MAX = 1 << 20  # samples kept between drains (~3.6 h at 80 Hz); the oldest go first
_RECV_POLL_S = 0.05
_LOG_FIELDS = ("t_recv", "seq", "t_sent", "raw", "value", "armed", "collision")
_LOG_DTYPES = (np.float64, np.int64, np.float64, np.int64, np.float64, np.bool_, np.bool_)

log = logging.getLogger(__name__)


class SensorError(NinjaError):
    """The sensor link cannot be used: no samples arrive, or the server's host is unknown."""


class CalibrationError(NinjaError):
    """Calibration phases do not separate: no threshold tells cutting flesh from hitting the core."""


@dataclass(frozen=True)
class SensorConfig:
    """How the client turns raw counts into collisions (threshold in counts, or newtons when
    `counts_per_newton` is set); `key_file` holds the link's key (None: `default_key_path()`)."""

    host: str = "127.0.0.1"
    port: int = DEFAULT_PORT
    threshold: float = 400_000.0
    counts_per_newton: float | None = None
    filter: str = "median"
    window: int = 3
    tare_samples: int = 16
    watchdog_s: float = 0.2
    connect_timeout_s: float = 2.0
    stuck_samples: int = 200  # this many identical raw values in a row → fault (0: never)
    key_file: str | None = None

    def __post_init__(self) -> None:
        if not self.host:
            raise ConfigError("sensor host must not be empty")
        if not 1 <= self.port <= 65535:
            raise ConfigError(f"sensor port must be in 1..65535, got {self.port}")
        if not math.isfinite(self.threshold):
            raise ConfigError(f"sensor threshold must be finite, got {self.threshold}")
        if self.counts_per_newton is not None and not (
            math.isfinite(self.counts_per_newton) and self.counts_per_newton != 0
        ):
            raise ConfigError(f"counts_per_newton must be finite and non-zero, got {self.counts_per_newton}")
        if self.filter not in ("median", "mean"):
            raise ConfigError(f"sensor filter must be median or mean, got {self.filter!r}")
        if self.window < 1:
            raise ConfigError(f"sensor filter window must be >= 1 sample, got {self.window}")
        if self.tare_samples < 1:
            raise ConfigError(f"tare_samples must be >= 1, got {self.tare_samples}")
        if self.stuck_samples < 0:
            raise ConfigError(f"stuck_samples must be >= 0 (0: off), got {self.stuck_samples}")
        if self.key_file is not None and not (isinstance(self.key_file, str) and self.key_file.strip()):
            raise ConfigError(f"sensor key_file must be a path, got {self.key_file!r}")
        for name in ("watchdog_s", "connect_timeout_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ConfigError(f"sensor {name} must be > 0 s, got {value}")


@dataclass(frozen=True)
class SensorStats:
    """Counters since start().

    received: samples taken in order (the tare's included); dropped: sequence numbers skipped
    and never seen since; reordered: samples that came after a later one (discarded as stale);
    replayed: authentic samples already seen or too old for their session, or from an earlier
    session (discarded); rejected: datagrams that are not an authentic SAMPLE (bad MAC,
    malformed, another protocol version, another type); sessions: server starts seen;
    rate_hz: over the last second; value: latest tared, filtered signal (None before the tare);
    zero: the tare in raw counts (None before it).
    """

    received: int
    dropped: int
    reordered: int
    replayed: int
    rejected: int
    sessions: int
    rate_hz: float
    value: float | None
    zero: float | None


class SensorClient:
    """Registers with a sensor server and keeps `collision` and `fault` (threading.Events) current.

    Set `armed` to let the signal raise `collision`; `rearm()` clears it. `fault` stays set once
    raised: a sensor that went silent is not trusted again in the same run. `on_event("collision")`
    and `on_event("fault")` are called from the client's threads, so keep them short.
    """

    def __init__(self, config: SensorConfig, on_event: Callable[[str], None] | None = None) -> None:
        self.config = config
        self._key_path = config.key_file or default_key_path()
        self._link = Link(read_key(self._key_path))
        self._control_seq = itertools.count()
        self.on_event = on_event
        self.armed = False
        self.collision = threading.Event()
        self.collision_time: float | None = None
        self.fault = threading.Event()
        self.fault_reason: str | None = None
        self.fault_time: float | None = None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._tared = threading.Event()
        self._sock: socket.socket | None = None
        self._server: tuple[str, int] | None = None
        self._threads: list[threading.Thread] = []
        self._started = self._closed = False
        self._tare: list[int] = []
        self._zero: float | None = None
        self._window: deque[float] = deque(maxlen=config.window)
        self._value: float | None = None
        self._session: bytes | None = None
        self._stamp = -math.inf  # the server time of the newest sample taken
        self._last_seq: int | None = None
        self._first_seq = 0
        self._seen: set[int] = set()
        self._received = self._dropped = self._reordered = self._replayed = self._rejected = 0
        self._sessions = 0
        self._why_rejected = ""
        self._bad_before = (0, 0)  # (rejected, replayed) when the last sample was taken
        self._arrivals: deque[float] = deque(maxlen=8192)
        self._last_arrival = 0.0
        self._last_register = -math.inf
        self._last_raw: int | None = None
        self._repeats = 0
        self._log: deque[tuple] = deque(maxlen=LOG_MAX)

    @property
    def zero(self) -> float | None:
        return self._zero

    def start(self) -> None:
        """Register, tare on the first `tare_samples` samples, start the watchdog (no-op if started)."""
        if self._closed:
            raise SensorError("this sensor client is closed; make a new one")
        if self._started:
            return
        cfg = self.config
        try:
            self._server = socket.getaddrinfo(cfg.host, cfg.port, socket.AF_INET, socket.SOCK_DGRAM)[0][4][:2]
        except (socket.gaierror, UnicodeError):
            raise SensorError(f"cannot resolve the sensor host {cfg.host!r}") from None
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.bind(("0.0.0.0", 0))
        self._sock.settimeout(_RECV_POLL_S)
        self._started = True
        self._spawn(self._receive, "sensor-receive")
        if not self._tared.wait(cfg.connect_timeout_s):
            received = self._received
            self.close()
            where = f"{cfg.host}:{cfg.port}"
            if received == 0:
                raise SensorError(
                    f"no samples from {where} within {cfg.connect_timeout_s:g}s: "
                    + (
                        self._bad_news()
                        or f"is `roboninja sensor serve` running, with the same key as {self._key_path}? "
                        "(a server ignores a client with another key)"
                    )
                )
            raise SensorError(
                f"only {received} of {cfg.tare_samples} tare samples from {where} "
                f"within {cfg.connect_timeout_s:g}s: is the server's rate that low?"
            )
        self._spawn(self._watch, "sensor-watchdog")

    def rearm(self) -> None:
        """Clear `collision` and the filter window, so the peak that raised it cannot raise it again."""
        with self._lock:
            self._window.clear()
            self.collision_time = None
            self.collision.clear()

    def stats(self) -> SensorStats:
        with self._lock:
            now = time.monotonic()
            while self._arrivals and self._arrivals[0] < now - RATE_WINDOW_S:
                self._arrivals.popleft()
            n = len(self._arrivals)
            span = self._arrivals[-1] - self._arrivals[0] if n >= 2 else 0.0
            return SensorStats(
                received=self._received,
                dropped=self._dropped,
                reordered=self._reordered,
                replayed=self._replayed,
                rejected=self._rejected,
                sessions=self._sessions,
                rate_hz=(n - 1) / span if span > 0 else 0.0,
                value=self._value,
                zero=self._zero,
            )

    def drain(self) -> dict[str, np.ndarray]:
        """Return and forget the samples logged since the last drain (after the tare), one array per
        field: t_recv, seq, t_sent, raw, value (tared, filtered), armed, collision (raised here)."""
        with self._lock:
            rows = list(self._log)
            self._log.clear()
        columns = list(zip(*rows, strict=True)) if rows else [()] * len(_LOG_FIELDS)
        return {
            name: np.array(column, dtype=dtype)
            for name, column, dtype in zip(_LOG_FIELDS, columns, _LOG_DTYPES, strict=True)
        }

    def close(self) -> None:
        """Unregister and stop; safe to call twice and from an on_event callback."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        for thread in self._threads:
            if thread is not threading.current_thread():
                thread.join(1.0)
        if self._sock is not None:  # after the receiver stopped, so no REGISTER follows it
            self._send(self._link.unregister(next(self._control_seq)))
            self._sock.close()

    def __enter__(self) -> SensorClient:
        self.start()
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    def _spawn(self, target: Callable[[], None], name: str) -> None:
        thread = threading.Thread(target=target, name=name, daemon=True)
        self._threads.append(thread)
        thread.start()

    def _send(self, data: bytes) -> None:
        with contextlib.suppress(OSError):  # no route yet (Wi-Fi coming up): the next REGISTER retries
            self._sock.sendto(data, self._server)

    def _emit(self, kind: str) -> None:
        if self.on_event is None:
            return
        try:
            self.on_event(kind)
        except Exception:  # a broken callback must not stop the receiver or the watchdog
            log.exception("sensor on_event(%r) raised", kind)

    def _receive(self) -> None:
        sock = self._sock
        while not self._stop.is_set():
            now = time.monotonic()
            if now - max(self._last_arrival, self._last_register) > REGISTER_EVERY_S:
                self._last_register = now
                self._send(self._link.register(next(self._control_seq)))
            try:
                data = sock.recv(256)
            except TimeoutError:
                continue
            except OSError:  # ICMP "port unreachable" for a REGISTER sent before the server was up
                continue
            self._handle(data, time.time())

    def _handle(self, data: bytes, t_recv: float) -> None:
        try:
            message = self._link.decode(data)
        except ProtocolError as e:
            message, why = None, str(e)
        else:
            why = f"a {type(message).__name__}, not a Sample"
        raised = False
        with self._lock:
            if not isinstance(message, Sample):
                self._rejected += 1
                self._why_rejected = why
                return
            if not self._admit(message):
                return
            self._received += 1
            self._bad_before = (self._rejected, self._replayed)
            self._last_arrival = time.monotonic()
            self._arrivals.append(self._last_arrival)
            stuck = self._same_raw(message.value)
            if self._zero is None:
                self._tare.append(message.value)
                if len(self._tare) >= self.config.tare_samples:
                    self._zero = float(statistics.median(self._tare))
                    self._tared.set()
                return
            x = message.value - self._zero
            if self.config.counts_per_newton is not None:
                x /= self.config.counts_per_newton
            self._window.append(x)
            if self.config.filter == "median":
                value = statistics.median(self._window)
            else:
                value = math.fsum(self._window) / len(self._window)
            self._value = value
            armed = self.armed
            if armed and value > self.config.threshold and not self.collision.is_set():
                self.collision_time = time.time()
                self.collision.set()
                raised = True
            self._log.append((t_recv, message.seq, message.timestamp, message.value, value, armed, raised))
        if raised:
            self._emit("collision")
        if stuck:
            self._emit("fault")

    def _same_raw(self, raw: int) -> bool:
        """Count identical raw values in a row; True once, when they reach `stuck_samples`. A strain
        gauge's ADC always shows a few counts of noise: a flat line is a broken link (or a twin
        whose world is not sending), and cutting blind must stop."""
        self._repeats = self._repeats + 1 if raw == self._last_raw else 1
        self._last_raw = raw
        limit = self.config.stuck_samples
        if not limit or self._repeats != limit or self.fault.is_set():
            return False
        self.fault_reason = (
            f"sensor stuck: the same raw value {raw} {limit} times in a row (is the load cell connected?)"
        )
        self.fault_time = time.time()
        self.fault.set()
        return True

    def _admit(self, sample: Sample) -> bool:
        """Update the session and the loss/replay/reorder counts; True when `sample` is the newest yet."""
        if sample.session != self._session:
            if sample.timestamp <= self._stamp:
                self._replayed += 1  # resent from an earlier session: never switch back to one
                return False
            # A server started (or restarted): its numbering starts again. A half-done tare starts
            # over, so that it holds one session's samples only.
            self._session, self._last_seq, self._sessions = sample.session, None, self._sessions + 1
            self._seen.clear()
            self._tare.clear()
        seq, last = sample.seq, self._last_seq
        if last is None or seq > last:
            if last is not None:
                self._dropped += seq - last - 1
            else:
                self._first_seq = seq
            self._last_seq, self._stamp = seq, max(self._stamp, sample.timestamp)
            self._seen.add(seq)
            if len(self._seen) > 2 * RECENT_SEQS:
                self._seen = {s for s in self._seen if s > seq - RECENT_SEQS}
            return True
        if seq <= last - RECENT_SEQS or seq < self._first_seq or seq in self._seen:
            self._replayed += 1  # seen, or too old to tell: taken again, it would be stale anyway
        else:
            self._reordered += 1
            self._dropped -= 1  # counted in a gap when a later one came first: it did arrive
            self._seen.add(seq)
        return False

    def _bad_news(self) -> str:
        """What came instead of samples since the last one taken: rejected and replayed packets."""
        rejected = self._rejected - self._bad_before[0]
        replayed = self._replayed - self._bad_before[1]
        news = []
        if rejected:
            news.append(
                f"{rejected} packets rejected (last: {self._why_rejected}): check the key file, "
                "or a forger on the network"
            )
        if replayed:
            news.append(f"{replayed} replayed packets ignored: someone resends captured packets")
        return "; ".join(news)

    def _watch(self) -> None:
        while not self._stop.wait(WATCHDOG_TICK_S):
            silent = time.monotonic() - self._last_arrival
            if silent > self.config.watchdog_s:
                with self._lock:
                    news = self._bad_news()
                reason = f"sensor silent for {silent * 1000:.0f} ms"
                self.fault_reason = f"{reason}; {news}" if news else reason
                self.fault_time = time.time()
                self.fault.set()
                self._emit("fault")
                return


@dataclass(frozen=True)
class PhaseStats:
    """Statistics of the tared, filtered signal over one calibration phase."""

    samples: int
    median: float
    p5: float
    p95: float
    p99: float
    max: float


def phase_stats(values: np.ndarray) -> PhaseStats:
    """Summarise one phase's signal; an empty phase means the link stopped, a user error."""
    values = np.asarray(values, dtype=np.float64)
    if values.size == 0:
        raise CalibrationError("no samples were recorded in a phase: is the sensor server still running?")
    p5, median, p95, p99 = np.percentile(values, [5, 50, 95, 99])
    return PhaseStats(int(values.size), float(median), float(p5), float(p95), float(p99), float(values.max()))


THRESHOLD_RULE = "midpoint of the flesh max and the core median"


def recommend_threshold(flesh: PhaseStats, core: PhaseStats) -> float:
    """The midpoint of the flesh max (no sample while cutting would have stopped the knife) and the
    core median (most samples on the core exceed it), so each side has the same margin."""
    if core.median <= flesh.max:
        raise CalibrationError(
            f"flesh and core overlap: the flesh max {flesh.max:,.0f} is not below the core median "
            f"{core.median:,.0f}, so no threshold separates them; press the knife firmly on the core, "
            "or check how the load cell is mounted"
        )
    return (flesh.max + core.median) / 2
