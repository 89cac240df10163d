"""Optical-flow backends behind one interface.

Every backend has ``estimate(frames_a, frames_b)``: uint8 RGB ``(N, H, W, 3)`` pairs in, float32
``(N, 2, H, W)`` flow (x, y) in pixels per frame out, from ``frames_a[i]`` to ``frames_b[i]``.
"""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np


class FlowError(ValueError):
    """Bad input to a flow backend, or a backend that cannot start (e.g. missing weights)."""


class FlowBackend(Protocol):
    name: str

    def estimate(self, frames_a: np.ndarray, frames_b: np.ndarray) -> np.ndarray:
        """uint8 (N, H, W, 3) RGB pairs -> float32 (N, 2, H, W) flow in px/frame."""
        ...


BACKENDS = ("dis", "raft")


def get_backend(name: str, **options: Any) -> FlowBackend:
    """Build the flow backend called ``name`` ("dis" or "raft") with backend-specific options.

    dis: ``preset`` ("ultrafast" | "fast" | "medium"), ``finest_scale``.
    raft: ``model`` ("raft_small" | "raft_large"), ``weights`` (state-dict path or "download"),
    ``device``, ``batch_size``, ``num_flow_updates``.
    """
    if name == "dis":
        from dance.flow.dis import DISBackend

        return DISBackend(**options)
    if name == "raft":
        from dance.flow.raft import RAFTBackend

        return RAFTBackend(**options)
    raise FlowError(f"unknown flow backend {name!r}; choose one of {', '.join(BACKENDS)}")


def check_pairs(frames_a: np.ndarray, frames_b: np.ndarray) -> None:
    """Raise FlowError unless both are uint8 (N, H, W, 3) arrays of the same shape."""
    for label, frames in (("frames_a", frames_a), ("frames_b", frames_b)):
        if not isinstance(frames, np.ndarray) or frames.ndim != 4 or frames.shape[-1] != 3:
            shape = getattr(frames, "shape", None)
            raise FlowError(f"{label} must be an (N, H, W, 3) RGB array, got shape {shape}")
        if frames.dtype != np.uint8:
            raise FlowError(f"{label} must be uint8, got {frames.dtype}")
    if frames_a.shape != frames_b.shape:
        raise FlowError(f"frame batches differ in shape: {frames_a.shape} vs {frames_b.shape}")
