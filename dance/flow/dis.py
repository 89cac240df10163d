"""OpenCV DIS optical flow: runs everywhere, needs no weights."""

from __future__ import annotations

import collections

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

    def __init__(self, preset: str = "medium", finest_scale: int | None = None) -> None:
        """``finest_scale``: the pyramid level DIS stops at (None: the preset's; medium stops at 1,
        half resolution). 0 follows thin limbs in small frames far better, at ~3x the time."""
        if preset not in PRESETS:
            raise FlowError(f"unknown DIS preset {preset!r}; choose one of {', '.join(PRESETS)}")
        if finest_scale is not None and not 0 <= finest_scale <= 4:
            raise FlowError(f"DIS finest_scale must be 0..4, got {finest_scale}")
        self.preset = preset
        self._finest_scale = finest_scale
        # OpenCV's DIS object gives a different flow for one frame size once it has run on another,
        # so each frame size gets its own: a result must not depend on what the backend saw before.
        self._by_size: collections.OrderedDict[tuple[int, int], cv2.DISOpticalFlow] = collections.OrderedDict()
        self.finest_scale = (finest_scale if finest_scale is not None
                             else cv2.DISOpticalFlow_create(PRESETS[preset]).getFinestScale())

    def _dis_for(self, size: tuple[int, int]) -> cv2.DISOpticalFlow:
        dis = self._by_size.get(size)
        if dis is None:
            dis = cv2.DISOpticalFlow_create(PRESETS[self.preset])
            if self._finest_scale is not None:
                dis.setFinestScale(self._finest_scale)
            self._by_size[size] = dis
            while len(self._by_size) > SIZES_KEPT:
                self._by_size.popitem(last=False)
        self._by_size.move_to_end(size)
        return dis

    def estimate(self, frames_a: np.ndarray, frames_b: np.ndarray) -> np.ndarray:
        """uint8 (N, H, W, 3) RGB pairs -> float32 (N, 2, H, W) flow (x, y) in px/frame."""
        check_pairs(frames_a, frames_b)
        n, h, w, _ = frames_a.shape
        out = np.empty((n, 2, h, w), dtype=np.float32)
        dis = self._dis_for((h, w))
        for i in range(n):
            gray_a = cv2.cvtColor(frames_a[i], cv2.COLOR_RGB2GRAY)
            gray_b = cv2.cvtColor(frames_b[i], cv2.COLOR_RGB2GRAY)
            flow = dis.calc(gray_a, gray_b, None)
            out[i] = flow.transpose(2, 0, 1)
        return out
