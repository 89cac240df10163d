"""A dance.flow backend behind a micro-batcher, shared by the flow service and the reward service's
in-process flow."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from dance.flow import get_backend
from services.common.batcher import MicroBatcher
from services.common.metrics import ServiceMetrics

WARM_UP_SIDE = 64


class FlowEstimator:
    """Frame pairs -> flow on one worker thread (backends such as DIS keep per-instance state that
    must not be used from two threads at once)."""

    def __init__(
        self, backend: str, options: dict[str, Any], *, max_batch: int, max_wait_ms: float, queue_size: int, upstream: Callable[[], int] | None = None
    ) -> None:
        """Builds a first backend now (FlowError for a bad name or options); work starts with
        start(). ``upstream``: as for MicroBatcher."""
        self._backend = get_backend(backend, **options)
        # The backend's own size rule (DIS crashes on some sizes), checked before anything is queued.
        self.check_size = getattr(self._backend, "check_size", None)
        self.description = f"flow backend {backend} {options or ''}".strip()
        self._batching = {"max_batch": max_batch, "max_wait_ms": max_wait_ms, "queue_size": queue_size, "upstream": upstream}
        self._batcher: MicroBatcher | None = None

    def _estimate(self, pairs: np.ndarray) -> tuple[np.ndarray]:
        return (self._backend.estimate(pairs[:, 0], pairs[:, 1]),)

    def start(self, metrics: ServiceMetrics) -> None:
        self._batcher = MicroBatcher("flow", self._estimate, metrics=metrics, **self._batching)
        self._batcher.start()

    def stop(self) -> None:
        if self._batcher is not None:
            self._batcher.stop()

    def warm_up(self) -> None:
        """One pair through the worker, so the first request does not pay for initialisation."""
        frames = np.zeros((1, 2, WARM_UP_SIDE, WARM_UP_SIDE, 3), np.uint8)
        self._batcher.run_sync(frames)

    async def estimate(self, frames_a: np.ndarray, frames_b: np.ndarray) -> np.ndarray:
        """uint8 (N, H, W, 3) pairs (checked by the caller) -> float32 (N, 2, H, W) flow in px/frame."""
        (flow,) = await self._batcher.run(np.stack([frames_a, frames_b], axis=1))
        return flow
