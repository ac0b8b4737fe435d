"""Dataset references: `kind@vN`, `kind@latest`, `kind@<hash-prefix>`, or a bare `kind`."""

from __future__ import annotations

import re
from dataclasses import dataclass

from ninja_cli.errors import RefError

KIND_RE = re.compile(r"^[a-z][a-z0-9-]*$")
_VERSION_RE = re.compile(r"^v([0-9]+)$")
_HASH_RE = re.compile(r"^[0-9a-f]{6,64}$")
MIN_HASH_PREFIX = 6


@dataclass(frozen=True)
class Ref:
    """A parsed reference; exactly one of `version`, `latest`, `hash_prefix` is set."""

    kind: str
    version: int | None = None
    hash_prefix: str | None = None

    @property
    def latest(self) -> bool:
        return self.version is None and self.hash_prefix is None

    def __str__(self) -> str:
        if self.version is not None:
            return f"{self.kind}@v{self.version}"
        if self.hash_prefix is not None:
            return f"{self.kind}@{self.hash_prefix}"
        return f"{self.kind}@latest"


def parse_ref(text: str) -> Ref:
    """Parse a reference string, or raise RefError saying what the forms are."""
    kind, _, selector = text.strip().partition("@")
    if not KIND_RE.match(kind):
        raise RefError(f"bad dataset reference {text!r}: expected kind@vN, kind@latest or kind@<hash>")
    if selector in ("", "latest"):
        return Ref(kind)
    if m := _VERSION_RE.match(selector):
        return Ref(kind, version=int(m.group(1)))
    if _HASH_RE.match(selector.lower()):
        return Ref(kind, hash_prefix=selector.lower())
    raise RefError(
        f"bad dataset reference {text!r}: after '@' use vN, latest, or at least "
        f"{MIN_HASH_PREFIX} hex digits of a content hash"
    )
