"""The sensor server (on the Pi, or locally for replay, synthetic and twin sources): reads a
`Source` at a fixed rate and streams one signed SAMPLE datagram per reading to every registered
client.

Unlike the authors' server, a datagram it cannot parse or authenticate is counted, never fatal,
HX711 glitch codes are dropped before they get a sequence number (so clients count real losses
only), and it stops cleanly on close(), SIGINT or SIGTERM.

Each start draws a new session nonce and numbers its samples from 0, so a client tells a
restarted server from a replay. Registrations are authenticated too, and held per client address
and session: an UNREGISTER counts only when its seq is newer than the last from that session,
and a session that unregistered cannot register again, so a captured message resent cannot stop
a live client's stream or revive an ended one. What is left to someone on the Wi-Fi is denial of
service (jamming, or crowding out MAX_CLIENTS with captured REGISTERs of clients that died
without UNREGISTER): silence, which the client's watchdog turns into a stop.
"""

from __future__ import annotations

import math
import signal
import socket
import threading
import time
from collections import OrderedDict, deque
from dataclasses import dataclass
from types import TracebackType

from ninja_cli.errors import ConfigError, NinjaError
from ninja_cli.hardware.protocol import (
    DEFAULT_PORT,
    Control,
    Link,
    ProtocolError,
    is_glitch,
)
from ninja_cli.hardware.sources import EndOfSource, Source

# A client that died without UNREGISTER stays registered (UDP cannot tell); the oldest
# registration is dropped past this many, so restarts of a controller do not pile up.
MAX_CLIENTS = 8
ENDED_SESSIONS = 256  # client sessions that unregistered, remembered so their REGISTERs stay dead
_POLL_S = 0.1  # how often the listener looks at the stop flag


class ServerError(NinjaError):
    """The sensor server cannot bind its port, or was used after close()."""


@dataclass(frozen=True)
class ServerStats:
    """Counters since the server started.

    sent: samples stamped and streamed (= the next seq); datagrams: sendto() calls that worked
    (sent × clients); clients: registered now; glitches: HX711 garbage codes dropped;
    rejected: received datagrams that were not an authentic REGISTER/UNREGISTER (bad MAC,
    malformed, another version, another type); replayed: authentic ones already used (an old seq,
    an ended session); send_errors: failed sendto() calls; empty_reads: source reads with no sample.
    """

    sent: int
    datagrams: int
    clients: int
    glitches: int
    rejected: int
    replayed: int
    send_errors: int
    empty_reads: int


class SensorServer:
    """Stream `source` at up to `rate` Hz on UDP `host:port` (port 0: any free one, see `address`),
    signed with the shared `key`."""

    def __init__(
        self,
        source: Source,
        key: bytes,
        port: int = DEFAULT_PORT,
        rate: float = 80.0,
        host: str = "0.0.0.0",
    ) -> None:
        if not (math.isfinite(rate) and rate > 0):
            raise ConfigError(f"--rate must be > 0 Hz, got {rate}")
        if not 0 <= port <= 65535:
            raise ConfigError(f"--port must be in 0..65535, got {port}")
        self.source = source
        self.rate = rate
        self.link = Link(key)
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._sock.bind((host, port))
        except OSError as e:
            self._sock.close()
            reason = e.strerror or str(e)
            raise ServerError(
                f"cannot bind UDP {host}:{port} ({reason}); is another server running?"
            ) from None
        self._sock.settimeout(_POLL_S)
        # address → (client session, its newest control seq)
        self._clients: OrderedDict[tuple[str, int], tuple[bytes, int]] = OrderedDict()
        self._ended: deque[bytes] = deque(maxlen=ENDED_SESSIONS)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._loop_done = threading.Event()
        self._loop_done.set()
        self._loop_thread: threading.Thread | None = None
        self._closed = False
        self._seq = 0
        self._datagrams = self._glitches = self._send_errors = self._empty = 0
        self._rejected = self._replayed = 0

    @property
    def address(self) -> tuple[str, int]:
        """The bound (host, port): the real port when constructed with port 0."""
        return self._sock.getsockname()

    def stats(self) -> ServerStats:
        with self._lock:
            clients = len(self._clients)
        return ServerStats(
            sent=self._seq,
            datagrams=self._datagrams,
            clients=clients,
            glitches=self._glitches,
            rejected=self._rejected,
            replayed=self._replayed,
            send_errors=self._send_errors,
            empty_reads=self._empty,
        )

    def serve_forever(self) -> None:
        """Stream until close(), SIGINT/SIGTERM (when run in the main thread) or the source's end."""
        if self._closed:
            raise ServerError("this sensor server is closed")
        self._loop_thread = threading.current_thread()
        self._loop_done.clear()
        previous = self._install_signal_handlers()
        listener = threading.Thread(target=self._listen, name="sensor-server-listen", daemon=True)
        listener.start()
        try:
            self._stream()
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler if handler is not None else signal.SIG_DFL)
            self._stop.set()
            listener.join(2 * _POLL_S + 1.0)
            self._loop_done.set()
            self._cleanup()

    def close(self) -> None:
        """Stop streaming, release the port and the source; safe to call twice or from any thread."""
        self._stop.set()
        if threading.current_thread() is not self._loop_thread:
            self._loop_done.wait(2.0)
        self._cleanup()

    def __enter__(self) -> SensorServer:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    def _install_signal_handlers(self) -> dict[int, object]:
        if threading.current_thread() is not threading.main_thread():
            return {}
        return {
            sig: signal.signal(sig, lambda *_: self._stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)
        }

    def _cleanup(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
        self._sock.close()
        self.source.close()

    def _listen(self) -> None:
        while not self._stop.is_set():
            try:
                data, addr = self._sock.recvfrom(64)
            except TimeoutError:
                continue
            except OSError:  # an ICMP error from an earlier send, or the socket closed on stop
                continue
            try:
                message = self.link.decode(data)
            except ProtocolError:
                self._rejected += 1
                continue
            if not isinstance(message, Control):
                self._rejected += 1
                continue
            with self._lock:
                if not self._control(message, addr):
                    self._replayed += 1

    def _control(self, message: Control, addr: tuple[str, int]) -> bool:
        """Apply an authentic REGISTER/UNREGISTER (under the lock); False when it was used before."""
        known = self._clients.get(addr)
        same = known is not None and known[0] == message.session
        if message.kind == "register":
            if message.session in self._ended or (same and message.seq <= known[1]):
                return False
            self._clients[addr] = (message.session, message.seq)
            self._clients.move_to_end(addr)
            while len(self._clients) > MAX_CLIENTS:
                self._clients.popitem(last=False)
            return True
        if not same or message.seq <= known[1]:
            return False
        del self._clients[addr]
        self._ended.append(message.session)
        return True

    def _stream(self) -> None:
        period = 1.0 / self.rate
        deadline = time.monotonic()
        while not self._stop.is_set():
            delay = deadline - time.monotonic()
            if delay > 0 and self._stop.wait(delay):
                return
            try:
                value = self.source.read()
            except EndOfSource:
                return
            stamp = time.time()
            # The next read is due one period after this one was, never earlier: a slow source
            # (the HX711 at 10 SPS) sets its own pace, a fast one is held to `rate`.
            deadline = max(deadline + period, time.monotonic())
            if value is None:
                self._empty += 1
                continue
            if is_glitch(value):
                self._glitches += 1
                continue
            data = self.link.sample(self._seq, stamp, value)
            self._seq += 1
            with self._lock:
                targets = list(self._clients)
            for addr in targets:
                try:
                    self._sock.sendto(data, addr)
                    self._datagrams += 1
                except OSError:
                    self._send_errors += 1
