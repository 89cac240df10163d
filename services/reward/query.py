"""A /reward request, checked: which motion and music inputs it has and that they agree on N."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from dance.music import N_FEATURES
from services.common.validation import SizeCheck, batch_count, finite_floats, frame_pairs, unprocessable

MAX_TRACK_ID_CHARS = 64


@dataclass(frozen=True)
class RewardQuery:
    """Exactly one motion input (frames_a + frames_b, or flows) and one music input (windows, or
    track_ids + track_frames), all with the same N."""

    n: int
    frames_a: np.ndarray | None = None
    frames_b: np.ndarray | None = None
    flows: np.ndarray | None = None
    windows: np.ndarray | None = None
    track_ids: list[str] | None = None
    track_frames: np.ndarray | None = None
    return_embeddings: bool = False


def parse_reward_query(values: dict[str, Any], *, window: int, max_items: int, check_size: SizeCheck | None = None) -> RewardQuery:
    """The query of decoded /reward values; ApiError 422/413 saying what is wrong.
    ``check_size``: the flow backend's frame-size rule, for frame pairs."""
    has_frames = "frames_a" in values or "frames_b" in values
    has_flows = "flows" in values
    if has_frames == has_flows:
        raise unprocessable("give exactly one motion input: frames_a + frames_b (uint8 frame pairs) or flows")
    has_windows = "windows" in values
    has_tracks = "track_ids" in values or "track_frames" in values
    if has_windows == has_tracks:
        raise unprocessable("give exactly one music input: windows, or track_ids + track_frames")

    fields: dict[str, Any] = {"return_embeddings": bool(values.get("return_embeddings", False))}
    sizes: dict[str, int] = {}
    if has_frames:
        fields["frames_a"], fields["frames_b"] = frame_pairs(values.get("frames_a"), values.get("frames_b"), max_items, check_size)
        sizes["frames_a"] = len(fields["frames_a"])
    else:
        flows = values["flows"]
        if flows.ndim != 4 or flows.shape[1] != 2 or min(flows.shape[2:]) < 1:
            raise unprocessable(f"flows must have shape (N, 2, H, W), got {list(flows.shape)}")
        fields["flows"] = finite_floats(flows, "flows")
        sizes["flows"] = len(flows)
    if has_windows:
        windows = values["windows"]
        expected = (2 * window + 1, N_FEATURES)
        if windows.ndim != 3 or windows.shape[1:] != expected:
            raise unprocessable(
                f"windows must have shape (N, {expected[0]}, {expected[1]}) for this model (window w={window}), "
                f"got {list(windows.shape)}"
            )
        fields["windows"] = finite_floats(windows, "windows")
        sizes["windows"] = len(windows)
    else:
        if "track_ids" not in values or "track_frames" not in values:
            raise unprocessable("a track reference needs both track_ids and track_frames")
        fields["track_ids"] = list(values["track_ids"])
        long_ids = [i for i, tid in enumerate(fields["track_ids"]) if len(tid) > MAX_TRACK_ID_CHARS]
        if long_ids:
            raise unprocessable(f"track_ids[{long_ids[0]}] is {len(fields['track_ids'][long_ids[0]])} characters long; track ids from POST /tracks have at most {MAX_TRACK_ID_CHARS}")
        fields["track_frames"] = np.asarray(values["track_frames"], dtype=np.int64).reshape(-1)
        sizes["track_ids"] = len(fields["track_ids"])
        sizes["track_frames"] = len(fields["track_frames"])
    if len(set(sizes.values())) > 1:
        listed = ", ".join(f"{name} has {size}" for name, size in sizes.items())
        raise unprocessable(f"inputs disagree on the number of items N: {listed}")
    n = batch_count(next(iter(sizes.values())), next(iter(sizes)), max_items)
    return RewardQuery(n=n, **fields)
