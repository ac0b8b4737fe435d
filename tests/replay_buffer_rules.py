"""diffusion_policy's dataset rules, restated for the tests of `evaluation` and `runs`.

diffusion_policy is no package on PyPI: its `ReplayBuffer` and `SequenceSampler` are files of
its repository, on zarr 2 and numba, so the tests cannot import them offline. They hold our
episode datasets to the rules those two apply instead: a zarr v2 group read node by node (no
consolidated metadata), `data/<key>` arrays sharing the first dimension, `meta/episode_ends`
int64 cumulative ends, and windows of `horizon` rows inside one episode, padded at its ends by
repeating the edge rows.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numcodecs
import numpy as np
import zarr

from ninja_cli import kinematics


def open_replay_buffer(path: Path) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """`data/*` and `episode_ends` read whole, as `ReplayBuffer.copy_from_path` loads a dataset
    into memory on zarr 2: each node's own v2 metadata, compressors numcodecs can build, and the
    constructor's check that every data array has `episode_ends[-1]` rows."""
    for node in ("data", "meta"):
        assert json.loads((path / node / ".zgroup").read_text())["zarr_format"] == 2, node
    for spec in [*(path / "data").glob("*/.zarray"), path / "meta" / "episode_ends" / ".zarray"]:
        meta = json.loads(spec.read_text())
        assert meta["zarr_format"] == 2, spec
        if meta["compressor"] is not None:
            numcodecs.get_codec(meta["compressor"])
    root = zarr.open_group(str(path), mode="r", zarr_format=2, use_consolidated=False)
    data = {key: array[:] for key, array in root["data"].arrays()}
    ends = root["meta"]["episode_ends"][:]
    assert ends.dtype == np.int64 and ends.ndim == 1 and len(ends)
    assert (np.diff(ends, prepend=0) > 0).all(), "every episode has a row"
    for key, value in data.items():
        assert value.shape[0] == ends[-1], key
    return data, ends


def sequence_indices(
    ends: np.ndarray, horizon: int, pad_before: int, pad_after: int
) -> list[tuple[int, int, int, int]]:
    """SequenceSampler's index: every window of `horizon` rows starting up to `pad_before` rows
    before an episode's first and ending up to `pad_after` after its last, clipped to the episode,
    as (buffer start, buffer end, sample start, sample end)."""
    pad_before = min(max(pad_before, 0), horizon - 1)
    pad_after = min(max(pad_after, 0), horizon - 1)
    out = []
    for start, end in zip(np.r_[0, ends[:-1]], ends, strict=True):
        length = int(end - start)
        for first in range(-pad_before, length - horizon + pad_after + 1):
            lo, hi = max(first, 0), min(first + horizon, length)
            out.append((int(start) + lo, int(start) + hi, lo - first, hi - first))
    return out


def sample_sequence(
    data: dict[str, np.ndarray], index: tuple[int, int, int, int], horizon: int
) -> dict[str, np.ndarray]:
    """One window as `SequenceSampler.sample_sequence` gives it: the first row repeated before the
    episode, the last after it."""
    b0, b1, s0, s1 = index
    out = {}
    for key, value in data.items():
        rows = value[b0:b1]
        out[key] = np.concatenate([np.repeat(rows[:1], s0, 0), rows, np.repeat(rows[-1:], horizon - s1, 0)])
    return out


def check_episode_dataset(path: Path, scene: dict[str, Any], horizon: int = 8, n_obs: int = 2) -> int:
    """Read an `evaluation` or `runs` version as a diffusion_policy user would (`data/pose` the
    observation, `data/action` the action; n_obs observations and horizon − n_obs + 1 actions
    per window, its usual padding) and check every action reached its row's pose. Returns the
    number of windows."""
    data, ends = open_replay_buffer(path)
    pose, action = data["pose"], data["action"]
    assert pose.shape == (len(pose), 3) and action.shape == (len(pose), 2)
    assert np.isfinite(action).all(), "a normalizer fitted on data/action would be NaN"
    start = np.array([*scene["knife_start"], 0.0])
    before = np.concatenate([start[None], pose[:-1]])
    before[np.r_[0, ends[:-1]]] = start  # each episode starts at the scene's start
    reached = kinematics.step(before, action, scene["step_length"])
    np.testing.assert_allclose(reached, pose, atol=1e-9)
    episode = np.repeat(np.arange(len(ends)), np.diff(ends, prepend=0))
    rows = {"pose": pose, "action": action, "episode": episode, "row": np.arange(len(pose))}
    indices = sequence_indices(ends, horizon, n_obs - 1, horizon - n_obs)
    assert len(indices) == ends[-1]  # with this padding, one window per row
    for index in indices:
        window = sample_sequence(rows, index, horizon)
        assert all(len(v) == horizon for v in window.values())
        assert len(set(window["episode"].tolist())) == 1, "a window crossed an episode boundary"
        moved = np.diff(window["row"]) == 1  # consecutive rows, not padding
        np.testing.assert_allclose(
            kinematics.step(window["pose"][:-1][moved], window["action"][1:][moved], scene["step_length"]),
            window["pose"][1:][moved],
            atol=1e-9,
        )
    return len(indices)
