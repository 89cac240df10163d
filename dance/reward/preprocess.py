"""Flow preparation for the flow encoder: whole-frame resize (serving) or random crop + resize
(training), with the flow vectors rescaled so they stay in pixels per frame at the new size."""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F


def _resize(flow: torch.Tensor, size: int) -> torch.Tensor:
    """``(N, 2, h, w)`` -> ``(N, 2, size, size)``; x scaled by size/w, y by size/h."""
    height, width = flow.shape[-2:]
    # Antialiasing matters when shrinking: a plain bilinear sample of a thin moving limb aliases.
    resized = F.interpolate(flow, size=(size, size), mode="bilinear", align_corners=False, antialias=True)
    gain = torch.tensor([size / width, size / height], dtype=resized.dtype).view(1, 2, 1, 1)
    return resized * gain


def _check_flow_shape(shape: tuple[int, ...]) -> None:
    if len(shape) != 4 or shape[1] != 2:
        raise ValueError(f"flow must be (N, 2, H, W); got shape {tuple(shape)}")


def _as_flow_tensor(flow: np.ndarray | torch.Tensor) -> torch.Tensor:
    tensor = torch.as_tensor(np.asarray(flow) if not isinstance(flow, torch.Tensor) else flow)
    _check_flow_shape(tuple(tensor.shape))
    return tensor.float()


def needs_resize(flow: np.ndarray | torch.Tensor, size: int) -> bool:
    """Whether `prepare_flow` of ``flow`` ``(N, 2, H, W)`` resizes (else it is a cheap cast)."""
    return tuple(flow.shape[-2:]) != (size, size)


def prepare_flow(flow: np.ndarray | torch.Tensor, size: int) -> np.ndarray:
    """Resizes the whole flow ``(N, 2, H, W)`` (pixels per frame) to ``(N, 2, size, size)`` float32."""
    if size < 1:
        raise ValueError(f"size must be positive; got {size}")
    if not needs_resize(flow, size):
        # torch's resize to the same size is the identity, bit for bit (tests/dance/reward), and
        # skipping it saves the serving path a torch call per request.
        flow = flow.numpy() if isinstance(flow, torch.Tensor) else np.asarray(flow)
        _check_flow_shape(flow.shape)
        return np.ascontiguousarray(flow, dtype=np.float32)
    with torch.no_grad():
        return _resize(_as_flow_tensor(flow), size).numpy()


def random_crop_flow(
    flow: np.ndarray | torch.Tensor,
    size: int,
    rng: np.random.Generator,
    crop_min: float,
    crop_max: float = 1.0,
) -> torch.Tensor:
    """Training view: per sample, a random crop keeping ``crop_min..crop_max`` of each side (drawn
    independently for height and width) at a random place, resized to ``(N, 2, size, size)``."""
    flow = _as_flow_tensor(flow)
    height, width = flow.shape[-2:]
    views = []
    for sample in flow:
        crop_h = max(1, round(height * rng.uniform(crop_min, crop_max)))
        crop_w = max(1, round(width * rng.uniform(crop_min, crop_max)))
        top = int(rng.integers(0, height - crop_h + 1))
        left = int(rng.integers(0, width - crop_w + 1))
        views.append(_resize(sample[None, :, top : top + crop_h, left : left + crop_w], size))
    return torch.cat(views)
