"""One module per pipeline stage: read inputs, call the library, commit exactly one version."""

from collections.abc import Callable

Progress = Callable[..., None]
"""How a stage reports progress to its caller: `(label, done, total, info="")`; the CLI draws bars."""
