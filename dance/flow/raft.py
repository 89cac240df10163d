"""RAFT optical flow (torchvision ``raft_small`` / ``raft_large``).

Weights come from a local state-dict file or torchvision's own download. Without either the
backend refuses to start: random RAFT weights produce flow that looks plausible but is noise.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torchvision.models import optical_flow

from dance.flow import FlowError, check_pairs

MODELS = {
    "raft_small": (optical_flow.raft_small, optical_flow.Raft_Small_Weights.DEFAULT),
    "raft_large": (optical_flow.raft_large, optical_flow.Raft_Large_Weights.DEFAULT),
}
# RAFT's feature pyramid downsamples by 8 and its correlation pyramid needs >= 128 px.
MULTIPLE = 8
MIN_SIDE = 128

NO_WEIGHTS_HELP = (
    "the RAFT backend needs weights: pass weights=PATH to a state-dict file saved with "
    "torch.save(model.state_dict(), PATH) from torchvision.models.optical_flow.{model}, or "
    "weights='download' to fetch torchvision's pretrained {model} (needs internet). "
    "The 'dis' backend needs no weights."
)


def padded_size(side: int) -> int:
    """Smallest size >= max(side, 128) that is a multiple of 8."""
    side = max(side, MIN_SIDE)
    return -(-side // MULTIPLE) * MULTIPLE


class RAFTBackend:
    """Batched RAFT inference; CUDA when available."""

    name = "raft"

    def __init__(
        self,
        model: str = "raft_small",
        weights: str | Path | None = None,
        device: str | None = None,
        batch_size: int = 8,
        num_flow_updates: int = 12,
        allow_random_weights: bool = False,
    ) -> None:
        """``allow_random_weights`` exists for plumbing tests only; it skips loading weights."""
        if model not in MODELS:
            raise FlowError(f"unknown RAFT model {model!r}; choose one of {', '.join(MODELS)}")
        if batch_size < 1 or num_flow_updates < 1:
            raise FlowError("batch_size and num_flow_updates must be >= 1")
        builder, pretrained = MODELS[model]
        if weights == "download":
            try:
                net = builder(weights=pretrained, progress=False)
            except Exception as exc:  # torchvision raises URLError/OSError/RuntimeError offline
                raise FlowError(f"could not download {model} weights: {exc}") from exc
        else:
            net = builder(weights=None)
            if weights is not None:
                try:
                    net.load_state_dict(_load_state_dict(Path(weights), model))
                except RuntimeError as exc:  # keys/shapes of another model
                    raise FlowError(f"weights {weights} do not fit {model}: {exc}") from exc
            elif not allow_random_weights:
                raise FlowError(NO_WEIGHTS_HELP.format(model=model))
        self.model_name = model
        self.device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
        self.batch_size = batch_size
        self.num_flow_updates = num_flow_updates
        self._net = net.eval().to(self.device)

    def estimate(self, frames_a: np.ndarray, frames_b: np.ndarray) -> np.ndarray:
        """uint8 (N, H, W, 3) RGB pairs -> float32 (N, 2, H, W) flow (x, y) in px/frame."""
        check_pairs(frames_a, frames_b)
        n, h, w, _ = frames_a.shape
        pad_h, pad_w = padded_size(h) - h, padded_size(w) - w
        out = np.empty((n, 2, h, w), dtype=np.float32)
        with torch.inference_mode():
            for start in range(0, n, self.batch_size):
                stop = min(start + self.batch_size, n)
                a = self._to_input(frames_a[start:stop], pad_h, pad_w)
                b = self._to_input(frames_b[start:stop], pad_h, pad_w)
                flows = self._net(a, b, num_flow_updates=self.num_flow_updates)
                out[start:stop] = flows[-1][:, :, :h, :w].float().cpu().numpy()
        return out

    def _to_input(self, frames: np.ndarray, pad_h: int, pad_w: int) -> torch.Tensor:
        x = torch.from_numpy(frames).to(self.device).permute(0, 3, 1, 2).float()
        x = x / 127.5 - 1.0
        # Replicated borders (not zeros) so the padding adds no false edges to match.
        return F.pad(x, (0, pad_w, 0, pad_h), mode="replicate")


def _load_state_dict(path: Path, model: str) -> dict:
    if not path.is_file():
        raise FlowError(f"RAFT weights file {path} does not exist; " + NO_WEIGHTS_HELP.format(model=model))
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise FlowError(f"could not read RAFT weights {path}: {exc}") from exc
    if not isinstance(state, dict):
        raise FlowError(f"RAFT weights {path} is not a state dict")
    return state
