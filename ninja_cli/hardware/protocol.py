"""The sensor link's wire format: small versioned little-endian struct messages, each carrying a
keyed MAC, never pickle.

The authors' Pi server sent one pickled dict per sample, so any peer on the Wi-Fi could run code
on the robot controller. Version 1 of this format fixed that, but anyone on the Wi-Fi could still
forge a collision, or poison the client with one SAMPLE of seq 2^63 so that every real sample
after it looked stale. Version 2 authenticates every datagram:

- Layout: header `<4sBB8s` = magic b"RNJS", version, message type, the sender's session nonce;
  then the type's body: SAMPLE `<Qdq` (seq, sender's time.time(), raw ADC counts), FORCE `<Qdd`
  (seq, time, newtons), REGISTER / UNREGISTER `<Q` (seq); then a 16-byte tag.
- The tag is keyed BLAKE2b (stdlib `hashlib`, so the Pi needs nothing more) of header and body,
  under a 32-byte key shared through a file (`roboninja sensor keygen`). It is compared in
  constant time before anything else in the datagram is believed.
- The session nonce is random per sender start (a server, a client, a twin world). It lets a
  receiver tell a restarted sender, whose numbering starts again, from a late or resent packet;
  a forger cannot make one without the key. What a receiver does with seq and session is its
  own business (`sensor.SensorClient`, `server.SensorServer`, `sources.TwinSource`).

`decode` rejects anything but an exact, known, finite, authentic message with a `ProtocolError`
naming the reason.
"""

from __future__ import annotations

import enum
import hashlib
import hmac
import math
import os
import secrets
import struct
from dataclasses import dataclass
from pathlib import Path

from ninja_cli.errors import InputFileError, NinjaError

MAGIC = b"RNJS"
PROTOCOL_VERSION = 2
DEFAULT_PORT = 23333
KEY_BYTES = 32
NONCE_BYTES = 8
TAG_BYTES = 16  # 128 bits: a forger's odds per datagram are 2^-128

_HEADER = struct.Struct(f"<4sBB{NONCE_BYTES}s")
_SAMPLE = struct.Struct("<Qdq")
_FORCE = struct.Struct("<Qdd")
_CONTROL = struct.Struct("<Q")
_PERSON = b"roboninja sensor"  # BLAKE2b's personalization: this key's tags mean nothing elsewhere
_UINT64_MAX = 2**64 - 1
_INT64_MIN, _INT64_MAX = -(2**63), 2**63 - 1

# What the authors' HX711 reader returned when a read went wrong (bits stuck high, a missed
# clock): never a real force, so the server drops them.
GLITCH_CODES = frozenset({-1, 655_359, 786_431} | {2 ** (19 + i) - 1 for i in range(6)})


class ProtocolError(NinjaError):
    """A datagram (or a value to encode) does not follow the wire format, or is not authentic."""


class MessageType(enum.IntEnum):
    SAMPLE = 1
    REGISTER = 2
    UNREGISTER = 3
    FORCE = 4


@dataclass(frozen=True)
class Sample:
    """One raw load-cell reading, stamped by the server when it was read."""

    session: bytes
    seq: int
    timestamp: float
    value: int


@dataclass(frozen=True)
class Force:
    """The digital twin's simulated knife force, for the twin server's load-cell model."""

    session: bytes
    seq: int
    timestamp: float
    force: float


@dataclass(frozen=True)
class Control:
    """A client (un)registering for samples: kind is "register" or "unregister"."""

    kind: str
    session: bytes
    seq: int


_BODY = {
    MessageType.SAMPLE: _SAMPLE,
    MessageType.REGISTER: _CONTROL,
    MessageType.UNREGISTER: _CONTROL,
    MessageType.FORCE: _FORCE,
}


def _check_seq(seq: int) -> None:
    if not 0 <= seq <= _UINT64_MAX:
        raise ProtocolError(f"seq {seq} is outside 0..2^64-1")


def _check_finite(name: str, x: float) -> None:
    if not math.isfinite(x):
        raise ProtocolError(f"non-finite {name} {x}")


class Link:
    """One end of the link: signs what it sends under `key` and its own session nonce (random
    unless given), and checks what it receives against the same key."""

    def __init__(self, key: bytes, session: bytes | None = None) -> None:
        if len(key) != KEY_BYTES:
            raise ProtocolError(f"a sensor key is {KEY_BYTES} bytes, got {len(key)}")
        self.session = os.urandom(NONCE_BYTES) if session is None else session
        if len(self.session) != NONCE_BYTES:
            raise ProtocolError(f"a session nonce is {NONCE_BYTES} bytes, got {len(self.session)}")
        # Keying BLAKE2b hashes a whole block; copying a keyed state is cheaper per datagram.
        self._mac = hashlib.blake2b(key=key, digest_size=TAG_BYTES, person=_PERSON)

    def _tag(self, data: bytes) -> bytes:
        mac = self._mac.copy()
        mac.update(data)
        return mac.digest()

    def _seal(self, kind: MessageType, body: bytes) -> bytes:
        data = _HEADER.pack(MAGIC, PROTOCOL_VERSION, kind, self.session) + body
        return data + self._tag(data)

    def sample(self, seq: int, timestamp: float, value: int) -> bytes:
        """A SAMPLE datagram; refuses what `decode` would refuse, so a bad value fails at the sender."""
        _check_seq(seq)
        _check_finite("timestamp", timestamp)
        if not _INT64_MIN <= value <= _INT64_MAX:
            raise ProtocolError(f"value of {len(str(abs(value)))} digits does not fit in int64")
        return self._seal(MessageType.SAMPLE, _SAMPLE.pack(seq, timestamp, value))

    def force(self, seq: int, timestamp: float, force: float) -> bytes:
        """A FORCE datagram (digital twin world → twin server)."""
        _check_seq(seq)
        _check_finite("timestamp", timestamp)
        _check_finite("force", force)
        return self._seal(MessageType.FORCE, _FORCE.pack(seq, timestamp, force))

    def register(self, seq: int) -> bytes:
        """Ask a server for its samples (re-sent while none flow: UDP may lose it, servers restart)."""
        _check_seq(seq)
        return self._seal(MessageType.REGISTER, _CONTROL.pack(seq))

    def unregister(self, seq: int) -> bytes:
        """Tell a server to stop sending, so it does not stream to a closed port."""
        _check_seq(seq)
        return self._seal(MessageType.UNREGISTER, _CONTROL.pack(seq))

    def decode(self, data: bytes) -> Sample | Force | Control:
        """Parse one datagram; anything but an exact, known, finite, authentic message is a
        `ProtocolError`. The tag is checked before the type, the length of the body or its values
        are looked at, so a forger learns nothing from the answer."""
        least = _HEADER.size + TAG_BYTES
        if len(data) < least:
            raise ProtocolError(f"{len(data)} bytes is too short for a message ({least} bytes at least)")
        magic, version, kind, session = _HEADER.unpack_from(data)
        if magic != MAGIC:
            raise ProtocolError(f"bad magic {magic!r} (expected {MAGIC!r})")
        if version != PROTOCOL_VERSION:  # named before the tag is checked: it tells of an old peer
            raise ProtocolError(f"protocol version {version} (this side speaks {PROTOCOL_VERSION})")
        if not hmac.compare_digest(self._tag(data[:-TAG_BYTES]), data[-TAG_BYTES:]):
            raise ProtocolError("bad MAC: a different key, or a forged or damaged datagram")
        try:
            kind = MessageType(kind)
        except ValueError:
            raise ProtocolError(f"unknown message type {kind}") from None
        body = _BODY[kind]
        expected = _HEADER.size + body.size + TAG_BYTES
        if len(data) != expected:
            raise ProtocolError(f"{kind.name} message is {len(data)} bytes, expected {expected}")
        fields = body.unpack_from(data, _HEADER.size)
        if kind is MessageType.REGISTER:
            return Control("register", session, *fields)
        if kind is MessageType.UNREGISTER:
            return Control("unregister", session, *fields)
        _check_finite("timestamp", fields[1])
        if kind is MessageType.SAMPLE:
            return Sample(session, *fields)
        _check_finite("force", fields[2])
        return Force(session, *fields)


def is_glitch(value: int) -> bool:
    """True for the HX711 garbage codes (see GLITCH_CODES), which carry no force."""
    return value in GLITCH_CODES


# --- the key file: 64 hex digits and a newline, so that it survives copy-paste and any editor


def default_key_path() -> Path:
    """$XDG_CONFIG_HOME/roboninja/sensor.key, or ~/.config/roboninja/sensor.key."""
    base = os.environ.get("XDG_CONFIG_HOME", "")
    root = Path(base) if os.path.isabs(base) else Path.home() / ".config"
    return root / "roboninja" / "sensor.key"


def read_key(path: Path | str | None = None) -> bytes:
    """The shared key in `path` (None: `default_key_path()`), or an InputFileError saying what to do."""
    path = default_key_path() if path is None else Path(path).expanduser()
    try:
        text = path.read_text(encoding="ascii")
    except FileNotFoundError:
        raise InputFileError(
            f"no sensor key at {path}: run `roboninja sensor keygen` on the workstation and copy the "
            "file to the Pi (or name one with --key-file, or sensor.key_file in the deploy config)"
        ) from None
    except UnicodeDecodeError:
        text = ""
    except OSError as e:
        raise InputFileError(f"cannot read the sensor key {path}: {e.strerror or e}") from None
    try:
        key = bytes.fromhex(text.strip())
    except ValueError:
        key = b""
    if len(key) != KEY_BYTES:
        raise InputFileError(
            f"{path} is not a sensor key ({2 * KEY_BYTES} hex digits, as `roboninja sensor keygen` writes)"
        )
    return key


def write_key(path: Path, force: bool = False) -> None:
    """Write a new random key to `path`, readable by its owner only; an existing file is kept unless
    `force` (every machine holding the old key must then get the new one)."""
    path = path.expanduser()
    flags = os.O_WRONLY | os.O_CREAT | (os.O_TRUNC if force else os.O_EXCL)
    try:
        path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
    except OSError as e:  # FileExistsError too: a file where a folder of the path should be
        raise InputFileError(f"cannot write the sensor key {path}: {e.strerror or e}") from None
    try:
        fd = os.open(path, flags, 0o600)
    except FileExistsError:
        raise InputFileError(f"{path} already exists: pass --force to replace the key") from None
    except OSError as e:
        raise InputFileError(f"cannot write the sensor key {path}: {e.strerror or e}") from None
    with os.fdopen(fd, "w", encoding="ascii") as f:
        os.fchmod(fd, 0o600)  # O_CREAT's mode does not apply to a file that existed (--force)
        f.write(secrets.token_hex(KEY_BYTES) + "\n")
