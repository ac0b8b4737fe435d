"""The load-cell link: wire format, sample sources, server, client and `roboninja sensor`, all on
127.0.0.1 with servers stopped at the end of each test."""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import math
import os
import random
import re
import select
import signal
import socket
import stat
import struct
import subprocess
import sys
import threading
import time
import types
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from ninja_cli.cli import sensor as cli_sensor
from ninja_cli.errors import ConfigError, InputFileError, NinjaError
from ninja_cli.hardware import protocol
from ninja_cli.hardware.calibration import load_config, tomllib  # tomli on Python 3.10
from ninja_cli.hardware.protocol import (
    GLITCH_CODES,
    KEY_BYTES,
    MAGIC,
    PROTOCOL_VERSION,
    Control,
    Force,
    Link,
    ProtocolError,
    Sample,
    default_key_path,
    is_glitch,
    read_key,
    write_key,
)
from ninja_cli.hardware.sensor import (
    CalibrationError,
    PhaseStats,
    SensorClient,
    SensorConfig,
    SensorError,
    phase_stats,
    recommend_threshold,
)
from ninja_cli.hardware.server import SensorServer, ServerError
from ninja_cli.hardware.sources import (
    HX711_MODULE,
    EndOfSource,
    HX711Source,
    ReplaySource,
    Source,
    SourceError,
    SyntheticSource,
    TwinSource,
)
from tests.test_cli import one_line_error

LOCAL = "127.0.0.1"
KEY = bytes(range(KEY_BYTES))
LINK = Link(KEY)  # a sender of this module's tests; servers and clients draw their own sessions
finite = st.floats(allow_nan=False, allow_infinity=False)
seqs = st.integers(0, 2**64 - 1)
messages = st.one_of(
    st.builds(LINK.sample, seqs, finite, st.integers(-(2**63), 2**63 - 1)),
    st.builds(LINK.force, seqs, finite, finite),
    st.builds(LINK.register, seqs),
    st.builds(LINK.unregister, seqs),
)


@pytest.fixture(autouse=True)
def default_key(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """KEY at the default key path of a config home of the test's own: a client or a server given no
    key file reads it, and nothing here ever reads the real home's key."""
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / "xdg"))
    path = default_key_path()
    path.parent.mkdir(parents=True)
    path.write_text(KEY.hex() + "\n")
    return path


def sign(data: bytes) -> bytes:
    """`data` and its tag under KEY, computed independently of `Link`: keyed BLAKE2b-128."""
    return data + hashlib.blake2b(data, key=KEY, digest_size=16, person=b"roboninja sensor").digest()


def wait_for(predicate, timeout: float = 3.0) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.002)


@contextlib.contextmanager
def serving(source: Source, rate: float = 400.0, port: int = 0) -> Iterator[SensorServer]:
    """A real server in a thread on 127.0.0.1 (port 0: any free one); stopped and joined on exit."""
    server = SensorServer(source, KEY, port=port, rate=rate, host=LOCAL)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield server
    finally:
        server.close()
        thread.join(3.0)
        assert not thread.is_alive()


def config(port: int, **kw) -> SensorConfig:
    return SensorConfig(host=LOCAL, port=port, **kw)


# ---------------------------------------------------------------- protocol


@given(seqs, finite, st.integers(-(2**63), 2**63 - 1))
def test_sample_round_trip(seq: int, t: float, value: int) -> None:
    assert LINK.decode(LINK.sample(seq, t, value)) == Sample(LINK.session, seq, t, value)


@given(seqs, finite, finite)
def test_force_round_trip(seq: int, t: float, force: float) -> None:
    assert LINK.decode(LINK.force(seq, t, force)) == Force(LINK.session, seq, t, force)


def test_control_round_trip_and_layout() -> None:
    assert LINK.decode(LINK.register(3)) == Control("register", LINK.session, 3)
    assert LINK.decode(LINK.unregister(4)) == Control("unregister", LINK.session, 4)
    data = LINK.sample(7, 1.5, -3)
    assert data[:4] == b"RNJS" and data[4] == PROTOCOL_VERSION == 2 and data[5] == 1
    assert data[6:14] == LINK.session and len(data) == 14 + 24 + 16
    assert struct.unpack("<Qdq", data[14:38]) == (7, 1.5, -3)
    assert sign(data[:-16]) == data  # the tag is keyed BLAKE2b-128 over header and body
    assert protocol.DEFAULT_PORT == 23333
    assert Link(KEY).session != Link(KEY).session  # a new session per sender start


@given(st.binary(max_size=80))
def test_decode_of_arbitrary_bytes_only_raises_protocol_error(data: bytes) -> None:
    with contextlib.suppress(ProtocolError):
        assert isinstance(LINK.decode(data), Sample | Force | Control)


@given(st.integers(0, 255), st.binary(min_size=8, max_size=8), st.binary(max_size=40))
def test_decode_of_any_signed_body_after_a_good_header_only_raises_protocol_error(
    kind: int, session: bytes, body: bytes
) -> None:
    with contextlib.suppress(ProtocolError):
        LINK.decode(sign(MAGIC + bytes([PROTOCOL_VERSION, kind]) + session + body))


@given(messages, st.data())
def test_truncated_or_extended_messages_are_refused(message: bytes, data: st.DataObject) -> None:
    cut = data.draw(st.integers(0, len(message) - 1))
    with pytest.raises(ProtocolError):
        LINK.decode(message[:cut])
    with pytest.raises(ProtocolError, match="bad MAC"):
        LINK.decode(message + data.draw(st.binary(min_size=1, max_size=16)))
    with pytest.raises(ProtocolError, match="bytes, expected"):  # signed, but the wrong length
        LINK.decode(sign(message[:-16] + b"\x00"))


@given(messages, st.data())
def test_a_flipped_bit_or_another_key_is_a_bad_mac(message: bytes, data: st.DataObject) -> None:
    bit = data.draw(st.integers(5 * 8, 8 * len(message) - 1))  # past magic and version
    flipped = bytearray(message)
    flipped[bit // 8] ^= 1 << (bit % 8)
    with pytest.raises(ProtocolError, match="bad MAC"):
        LINK.decode(bytes(flipped))
    other = data.draw(st.binary(min_size=KEY_BYTES, max_size=KEY_BYTES).filter(lambda k: k != KEY))
    with pytest.raises(ProtocolError, match="bad MAC"):
        Link(other).decode(message)


@given(messages, st.binary(min_size=4, max_size=4).filter(lambda m: m != MAGIC))
def test_wrong_magic_is_refused(message: bytes, magic: bytes) -> None:
    with pytest.raises(ProtocolError, match="magic"):
        LINK.decode(magic + message[4:])


@given(messages, st.integers(0, 255).filter(lambda v: v != PROTOCOL_VERSION))
def test_wrong_version_is_refused_and_named(message: bytes, version: int) -> None:
    with pytest.raises(ProtocolError, match=f"protocol version {version} "):
        LINK.decode(message[:4] + bytes([version]) + message[5:])


@given(messages, st.integers(5, 255))
def test_unknown_type_is_refused(message: bytes, kind: int) -> None:
    with pytest.raises(ProtocolError, match="unknown message type"):
        LINK.decode(sign(message[:5] + bytes([kind]) + message[6:-16]))


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_floats_are_refused_both_ways(bad: float) -> None:
    header = MAGIC + bytes([PROTOCOL_VERSION])
    with pytest.raises(ProtocolError, match="non-finite timestamp"):
        LINK.decode(sign(header + b"\x01" + LINK.session + struct.pack("<Qdq", 1, bad, 5)))
    with pytest.raises(ProtocolError, match="non-finite force"):
        LINK.decode(sign(header + b"\x04" + LINK.session + struct.pack("<Qdd", 1, 0.0, bad)))
    with pytest.raises(ProtocolError):
        LINK.sample(1, bad, 5)
    with pytest.raises(ProtocolError):
        LINK.force(1, 0.0, bad)


def test_encode_refuses_values_that_do_not_fit() -> None:
    with pytest.raises(ProtocolError, match="seq"):
        LINK.sample(-1, 0.0, 0)
    with pytest.raises(ProtocolError, match="int64"):
        LINK.sample(0, 0.0, 2**63)
    with pytest.raises(ProtocolError, match="32 bytes"):
        Link(b"short")
    assert issubclass(ProtocolError, NinjaError)


def test_keygen_writes_a_private_hex_key_and_keeps_an_existing_one(tmp_path: Path) -> None:
    path = tmp_path / "keys" / "sensor.key"
    write_key(path)
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert re.fullmatch(r"[0-9a-f]{64}\n", path.read_text())
    key = read_key(path)
    assert len(key) == KEY_BYTES
    with pytest.raises(InputFileError, match="already exists: pass --force"):
        write_key(path)
    assert read_key(path) == key
    path.chmod(0o644)
    write_key(path, force=True)
    assert read_key(path) != key and stat.S_IMODE(path.stat().st_mode) == 0o600


def test_key_file_errors_say_what_to_do(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    with pytest.raises(InputFileError, match=r"no sensor key at .*nope\.key: run `roboninja sensor keygen`"):
        read_key(tmp_path / "nope.key")
    bad = tmp_path / "bad.key"
    for text in ("hello", "ab" * 31, "\xff\xfe"):
        bad.write_text(text, encoding="latin-1")
        with pytest.raises(InputFileError, match="is not a sensor key"):
            read_key(bad)
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / "elsewhere"))
    assert default_key_path() == tmp_path / "elsewhere" / "roboninja" / "sensor.key"
    monkeypatch.setenv("XDG_CONFIG_HOME", "relative/ignored")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert default_key_path() == tmp_path / "home" / ".config" / "roboninja" / "sensor.key"
    with pytest.raises(InputFileError, match="roboninja sensor keygen"):
        SensorClient(config(23333))


def test_glitch_codes() -> None:
    expected = {-1, 655_359, 786_431, 524_287, 1_048_575, 2_097_151, 4_194_303, 8_388_607, 16_777_215}
    assert expected == GLITCH_CODES
    assert all(is_glitch(v) for v in expected)
    assert not any(is_glitch(v) for v in (0, 550_000, 1_300_000, 655_358, 524_288, -2))


# ---------------------------------------------------------------- sources


def test_synthetic_source_is_air_then_periodic_bumps() -> None:
    src = SyntheticSource(rate=1000, noise=0, contact_every_s=1.0, contact_s=0.2, contact_level=800_000)
    assert src.level(0.1) == 550_000 and src.level(0.95) == 550_000
    assert src.level(1.1) == pytest.approx(550_000 + 800_000)
    assert src.level(2.05) > 550_000 and src.level(2.3) == 550_000
    assert [src.read() for _ in range(3)] == [550_000] * 3
    a, b = SyntheticSource(seed=3, rate=1e6), SyntheticSource(seed=3, rate=1e6)
    assert [a.read() for _ in range(5)] == [b.read() for _ in range(5)]
    with pytest.raises(ConfigError):
        SyntheticSource(contact_every_s=1.0, contact_s=1.0)


def test_replay_plays_recorded_timing_then_ends_or_loops(tmp_path: Path) -> None:
    trace = tmp_path / "trace.csv"
    trace.write_text("t,value\n10.0,1\n10.02,2\n10.04,3\n")
    src = ReplaySource(trace)
    t0 = time.monotonic()
    assert [src.read() for _ in range(3)] == [1, 2, 3]
    assert 0.035 < time.monotonic() - t0 < 0.5
    with pytest.raises(EndOfSource):
        src.read()
    looped = ReplaySource(trace, rate=1000, loop=True)
    assert [looped.read() for _ in range(7)] == [1, 2, 3, 1, 2, 3, 1]
    single = tmp_path / "single.csv"
    single.write_text("value\n5\n6.0\n\n7\n")
    assert ReplaySource(single, rate=2000).read() == 5
    assert len(ReplaySource(single)) == 3
    no_header = tmp_path / "bare.csv"
    no_header.write_text("0,10\n0.001,11\n")
    assert ReplaySource(no_header).read() == 10


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("t,value\n0,1\n0.1,oops\n", "line 3: not a number"),
        ("time,force\n0,1\n", "line 1: expected a header"),
        ("t,value\n0,1\n0.1,2,3\n", "line 3: expected 2 field"),
        ("t,value\n0.5,1\n0.1,2\n", "line 3: t goes backwards"),
        ("t,value\n", "no samples"),
        ("", "empty trace"),
        ("t,value\n0,nan\n", "line 2: not a number"),
        ("t,value\n0,1\n1e300,2\n", "line 3: t = 1e+300 s is beyond"),
        ("t,value\n0,1\n7200,2\n", "line 3: t jumps 7200 s"),
        ("t,value\n0,1\n0.1,1e300\n", "line 3: value 1e+300 is outside the HX711's 24-bit range"),
        ("value\n-8388609\n", "line 2: value -8388609 is outside"),
    ],
)
def test_replay_names_the_bad_line(tmp_path: Path, text: str, needle: str) -> None:
    trace = tmp_path / "bad.csv"
    trace.write_text(text)
    with pytest.raises(SourceError, match=re.escape(needle)):
        ReplaySource(trace)


def test_replay_missing_file(tmp_path: Path) -> None:
    with pytest.raises(SourceError, match="no such file"):
        ReplaySource(tmp_path / "nope.csv")


def test_twin_source_models_the_load_cell_and_ignores_garbage() -> None:
    twin = TwinSource(0, KEY, zero=550_000, counts_per_newton=50_000.0)
    world = Link(KEY)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        addr = twin.address
        assert twin.read() == 550_000  # before any FORCE: the zero level
        tx.sendto(world.force(1, time.time(), 2.0), addr)
        tx.sendto(b"garbage", addr)
        tx.sendto(world.sample(5, 0.0, 1), addr)  # authentic, but not a FORCE
        tx.sendto(Link(os.urandom(KEY_BYTES), world.session).force(9, time.time(), 50.0), addr)  # forged
        wait_for(lambda: twin.read() == 650_000)
        wait_for(lambda: twin.rejected == 3)
        assert twin.forces == 1
        tx.sendto(world.force(0, time.time(), 9.0), addr)  # older than the latest: stale
        tx.sendto(world.force(1, time.time(), 9.0), addr)  # the latest, resent: stale
        tx.sendto(world.force(2, time.time(), -1.5), addr)
        wait_for(lambda: twin.read() == 475_000)
        assert twin.stale == 2
        tx.sendto(world.force(3, time.time(), 1e300), addr)
        wait_for(lambda: twin.read() == 2**23 - 2)  # the ADC saturates, short of the glitch code
        next_world = Link(KEY)  # the next deploy: a new session, numbered from 0 again
        tx.sendto(next_world.force(0, time.time(), 1.0), addr)
        wait_for(lambda: twin.read() == 600_000)
        tx.sendto(world.force(4, time.time() - 60, 30.0), addr)  # the earlier world's, resent
        tx.sendto(next_world.force(1, time.time(), 1.2), addr)
        wait_for(lambda: twin.read() == 610_000)
        assert twin.stale == 3 and twin.rejected == 3
    finally:
        tx.close()
        twin.close()


def test_twin_through_server_and_client() -> None:
    twin = TwinSource(0, KEY, zero=550_000, counts_per_newton=50_000.0)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    with serving(twin) as server, SensorClient(config(server.address[1], counts_per_newton=50_000.0)) as c:
        assert c.zero == 550_000
        tx.sendto(LINK.force(0, time.time(), 3.0), twin.address)
        wait_for(lambda: c.stats().value == pytest.approx(3.0))
    tx.close()


class FakeDigitalIO:
    def __init__(self, busy_polls: int = 0) -> None:
        self.busy_polls = busy_polls
        self.closed = False

    @property
    def is_active(self) -> bool:
        self.busy_polls -= 1
        return self.busy_polls >= 0

    def close(self) -> None:
        self.closed = True


def fake_hx711_module(values: list[int], fail: Exception | None = None) -> types.ModuleType:
    """Stands in for JoyIT_hx711py: read() returns the 24 bits as offset binary, as it does."""
    module = types.ModuleType(HX711_MODULE)

    instances: list = []

    class HX711:
        def __init__(self, dout: int, pd_sck: int, gain: int = 128) -> None:
            if fail is not None:
                raise fail
            self.pins = (dout, pd_sck)
            self.DOUT, self.PD_SCK = FakeDigitalIO(busy_polls=2), FakeDigitalIO()
            self.powered_down = False
            self.reads = 0
            instances.append(self)

        def read(self) -> int:
            value = values[self.reads % len(values)]
            self.reads += 1
            return (value & 0xFF_FFFF) ^ 0x80_0000

        def power_down(self) -> None:
            self.powered_down = True

    module.HX711 = HX711
    module.instances = instances
    return module


def install_fake_hx711(monkeypatch: pytest.MonkeyPatch, module: types.ModuleType | None) -> None:
    package = types.ModuleType("JoyIT_hx711py")
    monkeypatch.setitem(sys.modules, "JoyIT_hx711py", package if module is not None else None)
    monkeypatch.setitem(sys.modules, HX711_MODULE, module)


def test_hx711_source_reads_signed_counts_through_the_library(monkeypatch: pytest.MonkeyPatch) -> None:
    module = fake_hx711_module([550_000, -1_234, 2**23 - 1])
    install_fake_hx711(monkeypatch, module)
    src = HX711Source()
    hx = module.instances[0]
    assert hx.pins == (23, 24)
    assert [src.read(), src.read(), src.read()] == [550_000, -1_234, 2**23 - 1]
    hx.DOUT.busy_polls = 10**9  # never ready: a read gives up instead of hanging
    src.ready_timeout_s = 0.01
    assert src.read() is None
    src.close()
    src.close()
    assert hx.powered_down and hx.DOUT.closed and hx.PD_SCK.closed


def test_hx711_missing_or_broken_library_is_a_user_error(monkeypatch: pytest.MonkeyPatch) -> None:
    install_fake_hx711(monkeypatch, None)
    with pytest.raises(SourceError, match="pip install JoyIT-hx711py"):
        HX711Source()
    install_fake_hx711(monkeypatch, fake_hx711_module([0], fail=RuntimeError("GPIO busy")))
    with pytest.raises(SourceError, match=r"GPIO 5 \(DOUT\) / 6 \(SCK\): RuntimeError: GPIO busy"):
        HX711Source(5, 6)


def test_server_drops_hx711_glitch_codes(monkeypatch: pytest.MonkeyPatch) -> None:
    good = [550_000, 551_000, 549_000]
    glitches = [-1, 655_359, 786_431, 2**19 - 1, 2**23 - 1]
    pattern = [v for pair in zip(good * 2, [*glitches, good[0]], strict=True) for v in pair]
    install_fake_hx711(monkeypatch, fake_hx711_module(pattern))
    with serving(HX711Source(), rate=1000) as server, SensorClient(config(server.address[1])) as c:
        wait_for(lambda: c.stats().received >= 100)
        s = c.stats()
        raw = c.drain()["raw"]
        assert s.dropped == 0 and s.rejected == 0 and set(raw.tolist()) <= set(good)
        assert server.stats().glitches >= 40


# ---------------------------------------------------------------- server and client


def test_client_tares_and_collides_only_when_armed() -> None:
    events: list[str] = []
    src = SyntheticSource(rate=400, noise=2_000, contact_every_s=0.5, contact_s=0.1, contact_level=900_000)
    with serving(src, rate=400) as server:
        with SensorClient(config(server.address[1]), on_event=events.append) as client:
            assert abs(client.zero - 550_000) < 3_000  # the median of 16 air samples
            wait_for(lambda: client.stats().received > 0.65 * 400)  # past the first bump, unarmed
            log = client.drain()
            assert log["value"].max() > 400_000 and not log["collision"].any() and not log["armed"].any()
            assert not client.collision.is_set()
            client.armed = True
            assert client.collision.wait(1.0)  # the second bump, at 1.0 s
            log = client.drain()
            (raised,) = np.flatnonzero(log["collision"])
            assert log["value"][raised] > 400_000 and log["armed"][raised]
            assert 0 <= client.collision_time - log["t_sent"][raised] < 0.05
            wait_for(lambda: events == ["collision"])  # called from the receiver thread
            client.armed = False
            client.rearm()
            assert not client.collision.is_set() and client.collision_time is None
            s = client.stats()
            assert s.dropped == s.rejected == s.replayed == s.reordered == 0 and s.sessions == 1
            assert 300 < s.rate_hz < 500
            assert server.stats().clients == 1
        wait_for(lambda: server.stats().clients == 0)  # close() unregistered
        assert not client.fault.is_set()


def test_drain_is_typed_and_empties_the_log() -> None:
    with (
        serving(SyntheticSource(rate=500, contact_s=0)) as server,
        SensorClient(config(server.address[1])) as c,
    ):
        wait_for(lambda: c.stats().received > 30)
        log, again = c.drain(), c.drain()
        assert set(log) == {"t_recv", "seq", "t_sent", "raw", "value", "armed", "collision"}
        assert log["seq"].dtype == np.int64 and log["armed"].dtype == np.bool_ and len(log["seq"]) >= 14
        assert np.all(np.diff(log["seq"]) == 1) and np.all(log["t_recv"] >= log["t_sent"])
        assert len(again["seq"]) <= 2 and np.all(again["seq"] > log["seq"][-1])


class FakeServer:
    """A bare socket standing in for the server, holding the key, to send the client whatever a
    test crafts."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((LOCAL, 0))
        self.sock.settimeout(3.0)
        self.port = self.sock.getsockname()[1]
        self.link = Link(KEY)
        self.client: tuple[str, int] | None = None

    def answer_register(self, tare: list[int]) -> threading.Thread:
        def run() -> None:
            data, self.client = self.sock.recvfrom(64)
            assert self.link.decode(data).kind == "register"
            for seq, value in enumerate(tare):
                self.send(self.link.sample(seq, time.time(), value))

        thread = threading.Thread(target=run, daemon=True)
        thread.start()
        return thread

    def send(self, data: bytes) -> None:
        self.sock.sendto(data, self.client)


def tared_client(fake: FakeServer, **kw) -> SensorClient:
    """A started client of `fake`, tared on 16 samples at 550 000 counts."""
    fake.answer_register([550_000] * 16)
    client = SensorClient(config(fake.port, **kw))
    client.start()
    return client


def test_client_counts_crafted_datagrams_exactly_and_never_crashes() -> None:
    fake = FakeServer()
    tare = [550_000 + d for d in (-30, 10, 0, 20, -10, 30, 5, -5, 15, -15, 25, -25, 0, -1, 1, 0)]
    fake.answer_register(tare)
    client = SensorClient(config(fake.port))
    client.start()
    assert client.zero == 550_000.0 and client.stats().received == 16

    def good(seq: int, v: int = 0) -> bytes:
        return fake.link.sample(seq, time.time(), 550_000 + v)

    header = MAGIC + bytes([PROTOCOL_VERSION])
    crafted = [
        b"hello",
        b"",
        good(99)[:-3],  # truncated
        good(99) + b"\x00",  # trailing byte
        MAGIC + bytes([1]) + good(99)[5:],  # an older protocol version
        b"XXXX" + good(99)[4:],  # wrong magic
        sign(good(99)[:5] + b"\x09" + good(99)[6:-16]),  # unknown type
        sign(header + b"\x01" + fake.link.session + struct.pack("<Qdq", 99, math.nan, 0)),  # NaN time
        fake.link.force(99, 0.0, 1.0),  # authentic, but not for a client
        fake.link.register(0),
        os.urandom(300),
        Link(os.urandom(KEY_BYTES), fake.link.session).sample(99, time.time(), 0),  # another key
        good(16, 100),
        good(16, 999_999),  # replayed
        good(17, 100),
        good(20, 100),  # 18, 19 lost...
        good(19, 999_999),  # ...19 only late: reordered, not dropped
        good(19, 999_999),  # replayed late one
        good(21, 100),
        good(25, 100),  # 22, 23, 24 lost
        good(20, 999_999),  # replayed
        good(5, 999_999),  # a tare sample again: replayed
        good(26, 100),
    ]
    client.armed = True
    for data in crafted:
        fake.send(data)
    wait_for(lambda: client.stats().received == 22 and client.stats().rejected == 12)
    time.sleep(0.05)
    s = client.stats()
    assert (s.received, s.rejected, s.dropped, s.reordered, s.replayed) == (22, 12, 4, 1, 4)
    assert s.value == 100.0  # no stale or replayed value reached the filter
    assert client.drain()["seq"].tolist() == [16, 17, 20, 21, 25, 26]
    assert not client.collision.is_set()
    fake.send(good(27, 500_000))
    fake.send(good(28, 500_000))
    assert client.collision.wait(1.0)  # the receiver is still alive and working
    client.close()
    client.close()
    fake.sock.close()


def test_a_forged_seq_jump_is_rejected_and_the_stream_goes_on() -> None:
    """On protocol 1, one SAMPLE with seq 2^63 made every later real sample look stale: the client
    reported "sensor silent" while the server streamed, with `dropped` near 2^63."""
    src = SyntheticSource(rate=400, contact_s=0)
    with serving(src) as server, SensorClient(config(server.address[1])) as client:
        sniffed = server.link.session  # in the clear on the Wi-Fi; the key is not
        forger = Link(os.urandom(KEY_BYTES), sniffed)
        target = ("127.0.0.1", client._sock.getsockname()[1])
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
            tx.sendto(forger.sample(2**63, time.time() + 1e6, 9_000_000), target)
            tx.sendto(forger.sample(2**64 - 1, time.time() + 1e6, 9_000_000), target)
        before = client.stats().received
        wait_for(lambda: client.stats().received > before + 80)
        s = client.stats()
        assert s.rejected == 2 and s.dropped < 5 and s.sessions == 1
        assert not client.fault.is_set()


def test_a_wrong_key_is_a_clear_error_at_start(tmp_path: Path) -> None:
    other = tmp_path / "other.key"
    write_key(other)
    with serving(SyntheticSource(rate=400, contact_s=0)) as server:
        client = SensorClient(config(server.address[1], key_file=str(other), connect_timeout_s=0.5))
        with pytest.raises(SensorError, match=f"running, with the same key as {other}"):
            client.start()
        wait_for(lambda: server.stats().rejected >= 1)  # its REGISTERs did not count either
        assert server.stats().clients == 0


def test_a_replayed_collision_sample_cannot_raise_a_collision() -> None:
    fake = FakeServer()
    client = tared_client(fake, threshold=100_000, window=3)
    client.armed = True
    for seq in (16, 17):
        fake.send(fake.link.sample(seq, time.time(), 550_000))
    spike = fake.link.sample(18, time.time(), 900_000)  # one real spike: the median holds it back
    fake.send(spike)
    fake.send(fake.link.sample(19, time.time(), 550_000))
    for _ in range(5):  # captured and resent: one copy more in the window would make a collision
        fake.send(spike)
    fake.send(fake.link.sample(20, time.time(), 550_000))
    wait_for(lambda: client.stats().received == 21)
    wait_for(lambda: client.stats().replayed == 5)
    assert not client.collision.is_set() and client.stats().value == 0.0
    client.close()
    fake.sock.close()


def test_a_restarted_server_is_accepted_and_an_old_session_is_not() -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((LOCAL, 0))
        port = s.getsockname()[1]
    src = SyntheticSource(rate=400, contact_s=0)
    with serving(src, port=port) as first:
        client = SensorClient(config(port, watchdog_s=10.0))
        client.start()
        wait_for(lambda: client.stats().received > 40)
        old = first.link
    captured = old.sample(10**6, time.time() - 1.0, 9_000_000)  # of the first session, stamped then
    before = client.stats()
    with serving(SyntheticSource(rate=400, contact_s=0), port=port) as second:  # numbered from 0 again
        wait_for(lambda: client.stats().received > before.received + 40, timeout=5.0)  # re-registered
        target = ("127.0.0.1", client._sock.getsockname()[1])
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
            tx.sendto(captured, target)
        wait_for(lambda: client.stats().replayed == 1)
        s = client.stats()
        assert s.sessions == 2 and s.rejected == 0 and s.dropped == before.dropped
        assert client.drain()["seq"][-1] < 10**6 and second.stats().clients == 1
    client.close()


def test_a_resent_control_message_cannot_stop_a_stream() -> None:
    with serving(SyntheticSource(rate=400, contact_s=0)) as server:
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        tx.settimeout(1.0)
        peer = Link(KEY)
        tx.sendto(peer.register(0), server.address)
        wait_for(lambda: server.stats().clients == 1)
        tx.sendto(peer.register(0), server.address)  # resent: replayed
        tx.sendto(Link(os.urandom(KEY_BYTES), peer.session).unregister(1), server.address)  # forged
        tx.sendto(peer.unregister(1), server.address)
        wait_for(lambda: server.stats().clients == 0)
        tx.sendto(peer.register(0), server.address)  # an ended session stays ended
        tx.sendto(peer.register(2), server.address)
        tx.sendto(peer.unregister(1), server.address)
        wait_for(lambda: server.stats().replayed == 4)
        assert server.stats().clients == 0 and server.stats().rejected == 1
        tx.close()


def test_watchdog_faults_when_the_server_stops() -> None:
    events: list[str] = []
    server = SensorServer(SyntheticSource(rate=200, contact_s=0), KEY, port=0, rate=200, host=LOCAL)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    client = SensorClient(config(server.address[1], watchdog_s=0.1), on_event=events.append)
    try:
        client.start()
        time.sleep(0.2)
        assert not client.fault.is_set()
        server.close()
        thread.join(3.0)
        assert client.fault.wait(1.0)
        last = client.drain()["t_recv"][-1]
        assert client.fault_time - last <= 0.1 + 0.05
        assert re.fullmatch(r"sensor silent for \d+ ms", client.fault_reason)
        assert events == ["fault"]
    finally:
        client.close()
        server.close()


def test_the_fault_says_forged_packets_came_instead_of_samples() -> None:
    fake = FakeServer()
    client = tared_client(fake, watchdog_s=0.1)
    forger = Link(os.urandom(KEY_BYTES), fake.link.session)
    for seq in range(16, 53):  # the real stream stops; a forger's goes on
        fake.send(forger.sample(seq, time.time(), 550_000))
    fake.send(fake.link.sample(5, time.time(), 550_000))  # and a captured one, resent
    assert client.fault.wait(1.0)
    assert re.fullmatch(
        r"sensor silent for \d+ ms; 37 packets rejected \(last: bad MAC: .*\): check the key file, "
        r"or a forger on the network; 1 replayed packets ignored: someone resends captured packets",
        client.fault_reason,
    )
    client.close()
    fake.sock.close()


def test_fuzz_the_client_counts_every_bad_datagram_and_never_collides() -> None:
    """12 000 datagrams: authentic samples (some late), and random, truncated, extended, flipped,
    wrong-version, wrong-key, wrong-type, resent and earlier-session ones carrying a collision."""
    rng = random.Random(18)
    fake = FakeServer()
    client = tared_client(fake, threshold=100_000, watchdog_s=10.0)
    client.armed = True
    forger = Link(os.urandom(KEY_BYTES), fake.link.session)
    earlier = Link(KEY)
    hit = 9_000_000  # what every bad datagram carries: far over the threshold
    sent: list[bytes] = []
    held: list[bytes] = []
    expect = {"received": 16, "rejected": 0, "replayed": 0, "reordered": 0}
    newest, seq = 15, 16

    def good() -> bytes:
        nonlocal seq
        seq += 1
        return fake.link.sample(seq - 1, time.time(), 550_000 + rng.randint(-500, 500))

    def bad() -> bytes:
        kind = rng.randrange(8)
        real = fake.link.sample(rng.randrange(2**64), time.time(), hit)
        if kind == 0:
            return os.urandom(rng.randrange(0, 120))
        if kind == 1:
            return real[: rng.randrange(len(real))]
        if kind == 2:
            return real + os.urandom(rng.randrange(1, 20))
        if kind == 3:
            bit = rng.randrange(8 * len(real))
            return bytes(b ^ (1 << bit % 8 if i == bit // 8 else 0) for i, b in enumerate(real))
        if kind == 4:
            return real[:4] + bytes([rng.choice([0, 1, 3, 255])]) + real[5:]
        if kind == 5:
            return forger.sample(rng.choice([seq, 2**63, 2**64 - 1]), time.time() + 1e6, hit)
        if kind == 6:
            return fake.link.force(seq, time.time(), hit)
        return fake.link.register(seq)

    def authentic(data: bytes) -> bytes:
        """Count a new authentic sample as the client should: taken if newest, else late."""
        nonlocal newest
        got = LINK.decode(data)
        assert isinstance(got, Sample)
        if got.seq > newest:
            expect["received"] += 1
            newest = got.seq
        else:
            expect["reordered"] += 1
        sent.append(data)
        return data

    def one() -> bytes:
        r = rng.random()
        if r < 0.45:
            data = good()
            if rng.random() < 0.1:
                held.append(data)  # sent later, after newer ones
                return one()
            return authentic(data)
        if r < 0.55 and held:
            return authentic(held.pop(rng.randrange(len(held))))
        if r < 0.7 and sent:
            expect["replayed"] += 1
            return rng.choice(sent)
        if r < 0.72:
            expect["replayed"] += 1
            return earlier.sample(rng.randrange(2**64), time.time() - 3600, hit)
        expect["rejected"] += 1
        return bad()

    def counted() -> bool:
        return sum(getattr(client.stats(), k) for k in expect) == sum(expect.values())

    total = 0
    while total < 12_000 or held:
        for _ in range(50):  # paced, so that the socket's buffer never drops one
            fake.send(one() if total < 12_000 else authentic(held.pop()))
            total += 1
            if total >= 12_000 and not held:
                break
        wait_for(counted)
    s = client.stats()
    assert {k: getattr(s, k) for k in expect} == expect
    assert expect["rejected"] > 3000 and expect["replayed"] > 1500 and expect["reordered"] > 300
    assert s.dropped == 0 and s.sessions == 1
    assert not client.collision.is_set() and not client.fault.is_set()
    assert client.drain()["raw"].max() < 551_000
    client.close()
    fake.sock.close()


def test_fuzz_the_server_counts_every_bad_datagram_and_keeps_streaming() -> None:
    rng = random.Random(19)
    with serving(SyntheticSource(rate=400, contact_s=0)) as server:
        client = SensorClient(config(server.address[1], threshold=100_000))
        client.start()
        client.armed = True
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        peer, forger = Link(KEY), Link(os.urandom(KEY_BYTES))
        tx.sendto(peer.register(5), server.address)
        wait_for(lambda: server.stats().clients == 2)
        tx.sendto(peer.unregister(6), server.address)
        wait_for(lambda: server.stats().clients == 1)
        captured = [peer.register(5), peer.unregister(6), peer.register(7)]  # an ended session's
        expect = {"rejected": 0, "replayed": 0}

        def one() -> bytes:
            kind = rng.randrange(8)
            real = Link(KEY).register(rng.randrange(2**64))
            if kind == 7:
                expect["replayed"] += 1
                return rng.choice(captured)
            expect["rejected"] += 1
            if kind == 0:
                return os.urandom(rng.randrange(0, 100))
            if kind == 1:
                return real[: rng.randrange(len(real))]
            if kind == 2:
                return real + os.urandom(rng.randrange(1, 20))
            if kind == 3:
                return forger.register(rng.randrange(2**64))
            if kind == 4:
                return forger.unregister(rng.randrange(2**64))
            if kind == 5:
                return LINK.sample(0, time.time(), 9_000_000)
            return real[:-1] + bytes([real[-1] ^ 1])

        total = 0
        while total < 10_000:
            for _ in range(50):
                tx.sendto(one(), server.address)
                total += 1
            wait_for(lambda: server.stats().rejected + server.stats().replayed == sum(expect.values()))
        stats = server.stats()
        assert {"rejected": stats.rejected, "replayed": stats.replayed} == expect
        assert stats.clients == 1
        received = client.stats().received
        wait_for(lambda: client.stats().received > received + 40)  # the real client is still served
        s = client.stats()
        assert s.rejected == s.replayed == 0 and not client.collision.is_set() and not client.fault.is_set()
        client.close()
        tx.close()


def test_a_flat_line_is_a_fault_and_noise_is_not() -> None:
    """A disconnected cell (or a twin world that is not sending) reads one value forever."""
    events: list[str] = []
    flat = TwinSource(0, KEY)  # no FORCE ever arrives: the zero level, exactly, every sample
    with serving(flat) as server:
        client = SensorClient(config(server.address[1], stuck_samples=50), on_event=events.append)
        with client:
            assert client.fault.wait(2.0)
            assert client.fault_reason.startswith("sensor stuck: the same raw value 550000 50 times")
            assert events == ["fault"]
    with serving(SyntheticSource(rate=400, contact_s=0)) as server:
        client = SensorClient(config(server.address[1], stuck_samples=50))
        with client:
            time.sleep(0.5)
            assert not client.fault.is_set()


def test_a_failing_callback_does_not_stop_the_client() -> None:
    def on_event(kind: str) -> None:
        raise RuntimeError("boom")

    fake = FakeServer()
    fake.answer_register([0, 0])
    with SensorClient(config(fake.port, tare_samples=2, threshold=10), on_event=on_event) as client:
        client.armed = True
        fake.send(fake.link.sample(2, time.time(), 50))
        assert client.collision.wait(1.0)
        fake.send(fake.link.sample(3, time.time(), 50))
        wait_for(lambda: client.stats().received == 4)
    fake.sock.close()


def test_no_server_is_a_clear_error() -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((LOCAL, 0))
        port = s.getsockname()[1]  # bound, silent: nothing answers
        t0 = time.monotonic()
        with pytest.raises(
            SensorError, match=rf"no samples from 127.0.0.1:{port} within 0.3s: is `roboninja"
        ):
            SensorClient(config(port, connect_timeout_s=0.3)).start()
        assert time.monotonic() - t0 < 1.0
        assert LINK.decode(s.recvfrom(64)[0]).kind == "register"


@pytest.mark.parametrize(
    "bad",
    [
        {"port": 0},
        {"threshold": math.nan},
        {"counts_per_newton": 0.0},
        {"filter": "max"},
        {"window": 0},
        {"tare_samples": 0},
        {"watchdog_s": 0},
        {"connect_timeout_s": -1},
        {"host": ""},
        {"key_file": " "},
    ],
)
def test_config_is_validated(bad: dict) -> None:
    with pytest.raises(ConfigError):
        SensorConfig(**bad)


def test_the_deploy_config_names_a_key_file_relative_to_itself(tmp_path: Path) -> None:
    (tmp_path / "rig").mkdir()
    path = tmp_path / "rig" / "deploy.toml"
    path.write_text('[sensor]\nkey_file = "keys/sensor.key"\n')
    assert load_config(path).sensor["key_file"] == str(tmp_path / "rig" / "keys" / "sensor.key")
    assert load_config(None).sensor["key_file"] is None  # the default key path, at connect time
    path.write_text("[sensor]\nkey_file = 3\n")
    with pytest.raises(ConfigError, match="key_file must be a path"):
        load_config(path)


def test_mean_filter_and_newtons() -> None:
    fake = FakeServer()
    fake.answer_register([1_000, 1_000])
    cfg = config(fake.port, tare_samples=2, filter="mean", window=2, counts_per_newton=-100.0)
    with SensorClient(cfg) as client:
        fake.send(fake.link.sample(2, time.time(), 800))
        fake.send(fake.link.sample(3, time.time(), 600))
        wait_for(lambda: client.stats().received == 4)
        assert client.stats().value == pytest.approx(3.0)  # mean of 2 N and 4 N
    fake.sock.close()


def test_server_counts_bad_datagrams_and_registrations() -> None:
    with serving(SyntheticSource(rate=200, contact_s=0), rate=200) as server:
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        tx.settimeout(1.0)
        peer = Link(KEY)
        for data in (b"x", peer.sample(0, 0.0, 0), b"RNJS\x02\x02extra", peer.register(0)):
            tx.sendto(data, server.address)
        wait_for(lambda: server.stats().clients == 1)
        first, second = (peer.decode(tx.recv(64)) for _ in range(2))
        assert second.seq == first.seq + 1 and second.timestamp >= first.timestamp
        assert first.session == second.session == server.link.session
        tx.sendto(peer.unregister(1), server.address)
        wait_for(lambda: server.stats().clients == 0)
        assert server.stats().rejected == 3 and server.stats().sent > 0
        tx.close()


def test_server_port_in_use_is_a_user_error() -> None:
    with serving(SyntheticSource(contact_s=0)) as server, pytest.raises(ServerError, match="cannot bind UDP"):
        SensorServer(SyntheticSource(), KEY, port=server.address[1], host=LOCAL)


# ---------------------------------------------------------------- calibration


def stats_of(values) -> PhaseStats:
    return phase_stats(np.asarray(values, dtype=float))


def test_recommendation_is_the_midpoint_and_refuses_overlap() -> None:
    flesh, core = stats_of([90_000, 100_000, 110_000]), stats_of([580_000, 600_000, 620_000])
    assert recommend_threshold(flesh, core) == (110_000 + 600_000) / 2
    with pytest.raises(CalibrationError, match="flesh and core overlap"):
        recommend_threshold(stats_of([90_000, 700_000]), core)
    with pytest.raises(CalibrationError, match="no samples"):
        phase_stats(np.array([]))


class AfterRegister:
    """Holds `inner` back until a client registers, so a trace's phases start with the client."""

    def __init__(self, inner: Source) -> None:
        self.inner = inner
        self.server: SensorServer | None = None

    def read(self) -> int | None:
        if self.server is None or self.server.stats().clients == 0:
            time.sleep(0.002)
            return None
        return self.inner.read()

    def close(self) -> None:
        self.inner.close()


@dataclasses.dataclass(frozen=True)
class PatientConfig(SensorConfig):
    """A 5 s watchdog: a server thread in the test's own process can be starved past the real
    0.2 s under CI load (it was, once: "sensor silent for 247 ms"), which is not what a test of
    the calibration's phases checks."""

    watchdog_s: float = 5.0


def test_calibrate_records_phases_and_writes_the_threshold(cli, tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setattr(cli_sensor, "SensorConfig", PatientConfig)
    rng = np.random.default_rng(0)
    t = np.arange(0, 3.0, 1 / 200)
    level = np.where(t < 0.45, 0, np.where(t < 1.2, 100_000, 600_000)) + 550_000
    trace = tmp_path / "phases.csv"
    rows = "\n".join(
        f"{ti:.3f},{v}" for ti, v in zip(t, level + rng.integers(-500, 500, t.size), strict=True)
    )
    trace.write_text("t,value\n" + rows + "\n")
    source = AfterRegister(ReplaySource(trace))
    out = tmp_path / "cal.json"
    with serving(source, rate=200) as server:
        source.server = server
        doc = cli.json(
            "sensor",
            "calibrate",
            "--port",
            server.address[1],
            "--yes",
            "--seconds",
            "0.5",
            "--out",
            out,
            "--material",
            "kinetic sand",
        )
    phases = doc["phases"]
    assert abs(phases["air"]["median"]) < 2_000
    assert abs(phases["flesh"]["median"] - 100_000) < 2_000
    assert abs(phases["core"]["median"] - 600_000) < 2_000
    assert 300_000 < doc["threshold"] < 400_000
    assert doc["threshold"] == (phases["flesh"]["max"] + phases["core"]["median"]) / 2
    assert json.loads(out.read_text())["threshold"] == doc["threshold"]
    assert doc["material"] == "kinetic sand"
    head = f"[sensor]\nthreshold = {round(doc['threshold'], 3)!r}  # kinetic sand, calibrated "
    assert doc["toml"].startswith(head)
    assert tomllib.loads(doc["toml"])["sensor"]["threshold"] == round(doc["threshold"], 3)


# ---------------------------------------------------------------- CLI


def test_serve_in_a_subprocess_and_listen(cli, tmp_path: Path) -> None:
    exe = Path(sys.executable).with_name("roboninja")
    cmd = [
        str(exe),
        "sensor",
        "serve",
        "--source",
        "synthetic",
        "--host",
        LOCAL,
        "--port",
        "0",
        "--rate",
        "200",
    ]
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        ready, _, _ = select.select([proc.stderr], [], [], 30)
        assert ready, "serve printed nothing"
        line = proc.stderr.readline()
        match = re.search(r"on udp 127\.0\.0\.1:(\d+)", line)
        assert match, line
        result = cli.json("sensor", "listen", "--port", match.group(1), "--seconds", "1")
        assert result["received"] > 100 and 150 < result["rate_hz"] < 250 and result["dropped"] == 0
        assert abs(result["zero"] - 550_000) < 10_000 and result["fault"] is None
        proc.send_signal(signal.SIGTERM)
        stdout, stderr = proc.communicate(timeout=10)
        assert proc.returncode == 0, stderr
        assert "stopped:" in stderr and "Traceback" not in stderr and stdout == ""
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()


def test_listen_exits_2_after_it_reports_a_fault(cli) -> None:
    server = SensorServer(SyntheticSource(rate=400, contact_s=0), KEY, port=0, rate=400, host=LOCAL)
    streaming = threading.Thread(target=server.serve_forever, daemon=True)
    streaming.start()

    def kill_once_listened() -> None:
        wait_for(lambda: server.stats().sent > 100 and server.stats().clients == 1, timeout=10.0)
        server.close()

    killer = threading.Thread(target=kill_once_listened, daemon=True)
    killer.start()
    result = cli("sensor", "listen", "--port", server.address[1], "--seconds", "2", "--json")
    killer.join(3.0)
    streaming.join(3.0)
    assert result.exit_code == 2, result.output
    doc = json.loads(result.stdout)
    assert doc["fault"].startswith("sensor silent for") and doc["received"] > 16
    assert result.stderr.strip().splitlines()[-1].startswith("error: sensor fault: sensor silent for")


def test_keygen_refuses_to_overwrite_and_serve_needs_a_key(cli, tmp_path: Path, default_key: Path) -> None:
    path = tmp_path / "new" / "sensor.key"
    result = cli("sensor", "keygen", "--out", path)
    assert result.exit_code == 0 and str(path) in result.stderr
    assert stat.S_IMODE(path.stat().st_mode) == 0o600 and len(read_key(path)) == KEY_BYTES
    one_line_error(cli("sensor", "keygen", "--out", path), "already exists: pass --force")
    one_line_error(cli("sensor", "keygen"), str(default_key), "already exists")  # the default path
    assert read_key(default_key) == KEY
    assert cli.json("sensor", "keygen", "--out", path, "--force") == {"key_file": str(path)}
    missing = tmp_path / "none.key"
    for args in (("serve", "--source", "synthetic"), ("listen",), ("calibrate", "--yes")):
        result = cli("sensor", *args, "--key-file", missing)
        one_line_error(result, f"no sensor key at {missing}", "roboninja sensor keygen")


def test_cli_errors_are_one_line(cli, tmp_path: Path) -> None:
    far, huge = tmp_path / "far.csv", tmp_path / "huge.csv"
    far.write_text("t,value\n0,1\n1e300,2\n")
    huge.write_text("t,value\n0,1\n0.1,1e300\n")
    replay = ("sensor", "serve", "--source", "replay", "--host", LOCAL, "--port", "0", "--file")
    one_line_error(cli(*replay, far), "line 3: t = 1e+300 s is beyond")
    result = cli(*replay, huge)
    one_line_error(result, "line 3: value 1e+300 is outside")
    assert len(result.stderr) < 200  # no 300-digit number
    one_line_error(cli("sensor", "serve", "--source", "replay"), "--source replay needs --file")
    one_line_error(cli("sensor", "serve", "--source", "replay", "--file", tmp_path / "x.csv"), "no such file")
    one_line_error(cli("sensor", "serve", "--source", "synthetic", "--rate", "0"), "--rate")
    one_line_error(cli("sensor", "calibrate", "--phases", "air,bone", "--yes"), "unknown phase 'bone'")
    one_line_error(cli("sensor", "calibrate", "--phases", "air,core", "--yes"), "flesh and core")
    one_line_error(cli("sensor", "listen", "--seconds", "-1"), "--seconds")
    one_line_error(cli("sensor", "listen", "--port", "70000"), "port")
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((LOCAL, 0))
        port = str(s.getsockname()[1])
        busy = cli("sensor", "serve", "--source", "synthetic", "--host", LOCAL, "--port", port)
        one_line_error(busy, "cannot bind UDP")
        one_line_error(cli("sensor", "listen", "--port", port, "--seconds", "1"), "no samples from")


def test_help_explains_each_command(cli) -> None:
    assert "sensor" in cli("--help").stdout
    for command, needle in (("serve", "registered"), ("listen", "live"), ("calibrate", "threshold")):
        result = cli("sensor", command, "--help")
        assert result.exit_code == 0 and needle in result.stdout
