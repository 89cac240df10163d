"""Symmetric InfoNCE over a batch of (flow, music) pairs (paper §3.1, after van den Oord et al.)."""

from __future__ import annotations

import torch
import torch.nn.functional as F


def info_nce(
    z_flow: torch.Tensor,
    z_music: torch.Tensor,
    scale: torch.Tensor | float,
    ignore: torch.Tensor | None = None,
) -> torch.Tensor:
    """Mean of the flow->music and music->flow cross-entropies of scaled cosine similarities.

    ``z_flow``, ``z_music``: ``(N, D)``; row i of each is a positive pair, every other row a
    negative. ``scale``: the inverse temperature (a scalar). ``ignore``: optional ``(N, N)`` bool,
    True where pair (i, j), i != j, is neither positive nor negative (the same music moment), so it
    is left out of both softmaxes; the diagonal is never ignored. Returns a scalar; with N pairs it
    is log N when all similarities are equal and tends to 0 for matched, well-separated pairs.
    """
    if z_flow.shape != z_music.shape or z_flow.ndim != 2:
        raise ValueError(f"z_flow and z_music must both be (N, D); got {tuple(z_flow.shape)} and {tuple(z_music.shape)}")
    logits = scale * F.normalize(z_flow.float(), dim=1) @ F.normalize(z_music.float(), dim=1).T
    if ignore is not None:
        off_diagonal = ignore & ~torch.eye(len(logits), dtype=torch.bool, device=logits.device)
        logits = logits.masked_fill(off_diagonal, float("-inf"))
    targets = torch.arange(len(logits), device=logits.device)
    return 0.5 * (F.cross_entropy(logits, targets) + F.cross_entropy(logits.T, targets))


def same_moment_mask(music_ids: torch.Tensor, frames: torch.Tensor, tolerance: int) -> torch.Tensor:
    """``(N, N)`` bool: samples i, j share a music id and lie fewer than ``tolerance`` frames apart.

    ``music_ids``, ``frames``: ``(N,)`` integer tensors (music ids as indices into a track list).
    Two dancers on the same music at the same instant hear the same window, so calling one the
    other's negative would punish the model for being right.
    """
    same_music = music_ids[:, None] == music_ids[None, :]
    close = (frames[:, None] - frames[None, :]).abs() < tolerance
    return same_music & close
