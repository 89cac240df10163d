"""Checks of request arrays, done before anything is queued so a bad request disturbs no other."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from services.common.errors import ApiError

FLOAT_DTYPES = ("float16", "float32", "float64")
# Smaller frames carry no usable motion; the flow backend may refuse more sizes (check_size).
MIN_FRAME_SIDE = 8
# Flow is in pixels per frame and music features are of order 1-1000: values far beyond these are
# garbage, and near float32's limit they overflow inside the models to NaN.
MAX_ABS_VALUE = 1e6
SizeCheck = Callable[[int, int], None]


def unprocessable(message: str) -> ApiError:
    return ApiError(422, message)


def batch_count(n: int, name: str, max_items: int) -> int:
    if n < 1:
        raise unprocessable(f"{name} holds no items; send at least one")
    if n > max_items:
        raise ApiError(413, f"{name} holds {n} items; at most {max_items} per request (split the batch)")
    return n


def frame_pairs(frames_a: np.ndarray | None, frames_b: np.ndarray | None, max_items: int, check_size: SizeCheck | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Two uint8 (N, H, W, 3) batches of the same size; 422 saying what is wrong otherwise.
    ``check_size(h, w)`` is the flow backend's own rule (raising ValueError), so no frame reaches a
    native library that crashes on its size."""
    if frames_a is None or frames_b is None:
        raise unprocessable("frames need both frames_a and frames_b (the earlier and the later frame of each pair)")
    for name, frames in (("frames_a", frames_a), ("frames_b", frames_b)):
        if frames.dtype != np.uint8:
            raise unprocessable(f"{name} must be uint8 RGB, got dtype {frames.dtype}")
        if frames.ndim != 4 or frames.shape[-1] != 3:
            raise unprocessable(f"{name} must have shape (N, H, W, 3), got {list(frames.shape)}")
    if len(frames_a) != len(frames_b):
        raise unprocessable(f"frames_a has {len(frames_a)} frames but frames_b has {len(frames_b)}")
    if frames_a.shape[1:3] != frames_b.shape[1:3]:
        (ha, wa), (hb, wb) = frames_a.shape[1:3], frames_b.shape[1:3]
        raise unprocessable(
            f"the frames of a pair differ in size: frames_a is {ha}x{wa} but frames_b is {hb}x{wb} (H x W)"
        )
    height, width = frames_a.shape[1:3]
    if min(height, width) < MIN_FRAME_SIDE:
        raise unprocessable(f"frames of {height}x{width} are too small; each side needs at least {MIN_FRAME_SIDE} pixels")
    if check_size is not None:
        try:
            check_size(height, width)
        except ValueError as exc:
            raise unprocessable(f"frames_a, frames_b: {exc}") from None
    batch_count(len(frames_a), "frames_a", max_items)
    return frames_a, frames_b


def finite_floats(array: np.ndarray, name: str) -> np.ndarray:
    """``array`` as float32 (the models' dtype); 422 for a non-float dtype, any NaN/Inf (checked
    after the cast, so float64 values beyond float32 count as Inf) or a value beyond MAX_ABS_VALUE."""
    if array.dtype.name not in FLOAT_DTYPES:
        raise unprocessable(f"{name} must be float16, float32 or float64, got dtype {array.dtype}")
    with np.errstate(over="ignore", invalid="ignore"):
        cast = array.astype(np.float32, copy=False)
    finite = np.isfinite(cast)
    if not finite.all():
        bad = int(np.size(cast) - np.count_nonzero(finite))
        raise unprocessable(f"{name} holds {bad} NaN or Inf value(s) as float32 (the models' dtype)")
    if cast.size and float(np.abs(cast).max()) > MAX_ABS_VALUE:
        raise unprocessable(f"{name} has values up to {float(np.abs(cast).max()):.3g}; at most {MAX_ABS_VALUE:g} in magnitude are accepted")
    return cast
