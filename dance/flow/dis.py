"""OpenCV DIS optical flow: runs everywhere, needs no weights."""

from __future__ import annotations

import collections
import math
import threading
from concurrent.futures import ThreadPoolExecutor

import cv2
import numpy as np

from dance.flow import FlowError, check_pairs

PRESETS = {
    "ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
    "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
    "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
}
SIZES_KEPT = 8


class DISBackend:
    """Dense Inverse Search flow on grayscale frames."""

    name = "dis"

    def __init__(self, preset: str = "medium", finest_scale: int | None = None, threads: int = 1) -> None:
        """``finest_scale``: the pyramid level DIS stops at (None: the preset's; medium stops at 1,
        half resolution). 0 follows thin limbs in small frames far better, at ~3x the time.
        ``threads``: pairs of one call computed on this many threads at once (OpenCV releases the
        GIL); the flows are the same. Creating a backend turns OpenCV's own threads off."""
        if preset not in PRESETS:
            raise FlowError(f"unknown DIS preset {preset!r}; choose one of {', '.join(PRESETS)}")
        if finest_scale is not None and not 0 <= finest_scale <= 4:
            raise FlowError(f"DIS finest_scale must be 0..4, got {finest_scale}")
        if threads < 1:
            raise FlowError(f"DIS threads must be >= 1, got {threads}")
        # OpenCV spreads each DIS call over its own thread pool: on 64 px frames that spent 1.7-2.2
        # ms of CPU a pair against 0.9-1.2 ms on one thread, for the same flows bit for bit, and
        # CartPole trained 1.05-1.16x faster in-process without it (bench.train_steps, 2 cores).
        # Pairs run in parallel on ``threads`` instead. The setting is OpenCV's, for the process.
        cv2.setNumThreads(1)
        self.preset = preset
        self.threads = threads
        self._pool = ThreadPoolExecutor(threads, thread_name_prefix="dis") if threads > 1 else None
        self._local = threading.local()
        self._finest_scale = finest_scale
        preset_defaults = cv2.DISOpticalFlow_create(PRESETS[preset])
        self.finest_scale = finest_scale if finest_scale is not None else preset_defaults.getFinestScale()
        self._patch_size = preset_defaults.getPatchSize()

    def _dis_for(self, size: tuple[int, int]) -> cv2.DISOpticalFlow:
        # OpenCV's DIS object gives a different flow for one frame size once it has run on another,
        # so each frame size gets its own: a result must not depend on what the backend saw before.
        # And one per thread, since a DIS object is not safe to share.
        by_size = getattr(self._local, "by_size", None)
        if by_size is None:
            by_size = self._local.by_size = collections.OrderedDict()
        dis = by_size.get(size)
        if dis is None:
            dis = cv2.DISOpticalFlow_create(PRESETS[self.preset])
            if self._finest_scale is not None:
                dis.setFinestScale(self._finest_scale)
            by_size[size] = dis
            while len(by_size) > SIZES_KEPT:
                by_size.popitem(last=False)
        by_size.move_to_end(size)
        return dis

    def check_size(self, height: int, width: int) -> None:
        """FlowError unless frames of ``height`` x ``width`` are safe for DIS with this preset.

        OpenCV's DIS segfaults on some sizes (8-15 px high and >= 40 px wide with the medium
        preset), gives NaN flow on others and raises below a patch. The rule mirrors its
        DISOpticalFlowImpl::calc (OpenCV 4.x): the pyramid depth it picks from the frame size, and,
        when that is shallower than the finest scale, the patch size and depth it re-picks from the
        width alone, whose pyramid the height must still hold. Checked against every size up to
        34 x 4000 (both ways round) for each preset in a subprocess per size: tests/dance/flow."""
        if dis_size_safe(height, width, self._patch_size, self.finest_scale):
            return
        raise FlowError(
            f"frames of {height}x{width} (H x W) are not supported by DIS (preset {self.preset}): "
            f"{smallest_safe_hint(height, width, self._patch_size, self.finest_scale)}"
        )

    def estimate(self, frames_a: np.ndarray, frames_b: np.ndarray) -> np.ndarray:
        """uint8 (N, H, W, 3) RGB pairs -> float32 (N, 2, H, W) flow (x, y) in px/frame."""
        check_pairs(frames_a, frames_b)
        n, h, w, _ = frames_a.shape
        self.check_size(h, w)
        out = np.empty((n, 2, h, w), dtype=np.float32)

        def pairs(indices: range) -> None:
            dis = self._dis_for((h, w))
            for i in indices:
                gray_a = cv2.cvtColor(frames_a[i], cv2.COLOR_RGB2GRAY)
                gray_b = cv2.cvtColor(frames_b[i], cv2.COLOR_RGB2GRAY)
                out[i] = dis.calc(gray_a, gray_b, None).transpose(2, 0, 1)

        if self._pool is None or n < 2:
            pairs(range(n))
        else:
            parts = min(self.threads, n)
            for done in [self._pool.submit(pairs, range(k, n, parts)) for k in range(parts)]:
                done.result()
        return out


def dis_size_safe(height: int, width: int, patch: int, finest: int) -> bool:
    """Whether DIS with ``patch`` size and ``finest`` scale runs on ``height`` x ``width`` frames."""
    if min(height, width) < patch:
        return False
    # int() truncates toward zero, as the C++ casts do.
    coarsest = min(
        int(math.log(max(height, width) / (4.0 * patch)) / math.log(2.0) + 0.5),
        int(math.log(min(height, width) / patch) / math.log(2.0)),
    )
    if coarsest < 0:
        return False
    if coarsest >= finest:
        return True
    # autoSelectPatchSizeAndScales: patch and depth from the width only.
    repicked = 12 if finest in (3, 4) else 8
    depth = max(0, math.floor(math.log2(2.0 * width / (5.0 * repicked))))
    return (height >> depth) >= repicked and (width >> depth) >= repicked


def smallest_safe_hint(height: int, width: int, patch: int, finest: int) -> str:
    """What to send instead: the nearest taller frame of the same width that DIS accepts."""
    if min(height, width) < patch:
        return f"each side needs at least {max(patch, 12)} px"
    for taller in range(max(height, patch), 4 * max(height, width, patch) + 1):
        if dis_size_safe(taller, width, patch, finest):
            return f"frames {width} px wide need at least {taller} px of height (or resize them)"
    return "send frames of at least 16x16 px"
