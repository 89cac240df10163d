"""The two encoders of the reward model and their projection heads (paper §3.1, §3.3).

Flow side:  O_t (N, 2, S, S) pixels/frame -> x * gain / S -> E_o -> h^o (N, 512) -> f_o -> z^o.
Music side: m[t-w : t+w] (N, 2w+1, 35) raw  -> (m - mean) / std [-> per window] -> E_m -> centre -> h^m -> f_m -> z^m.

Both normalisations live inside the modules (and so inside the exported ONNX graphs): callers feed
what ``dance.reward.preprocess.prepare_flow`` and ``dance.reward.windows.music_windows`` give.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torchvision
from torch import nn

from dance.reward.config import ModelConfig
from dance.reward.windows import SIGNAL_COLUMNS

WINDOW_SPREAD_FLOOR = 0.25
"""With ``music_norm: window``, a window's spread of a column counts as at least this fraction of
the column's training-set std, so a near-constant stretch (a held note, silence) is not blown up
into noise."""


def _projection_head(config: ModelConfig) -> nn.Module:
    """Linear-GELU-Linear, as the paper's f_o and f_m."""
    return nn.Sequential(
        nn.Linear(config.embed_dim, config.head_hidden),
        nn.GELU(),
        nn.Linear(config.head_hidden, config.embed_dim),
    )


def _compact_cnn(channels: tuple[int, ...]) -> tuple[nn.Module, int]:
    """Stride-2 stages of two 3x3 convs each, global average pool; returns (net, width)."""
    layers: list[nn.Module] = []
    previous = 2
    for width in channels:
        layers += [
            nn.Conv2d(previous, width, 3, stride=2, padding=1, bias=False),
            nn.BatchNorm2d(width),
            nn.ReLU(inplace=True),
            nn.Conv2d(width, width, 3, padding=1, bias=False),
            nn.BatchNorm2d(width),
            nn.ReLU(inplace=True),
        ]
        previous = width
    layers += [nn.AdaptiveAvgPool2d(1), nn.Flatten()]
    return nn.Sequential(*layers), previous


def _torchvision_resnet(name: str) -> tuple[nn.Module, int]:
    """A torchvision ResNet without weights whose first conv takes the 2 flow channels."""
    # Zero-initialised last BN of each block: every block starts as identity, which keeps
    # activations at init O(1) (He et al., "Bag of Tricks") instead of growing through 16 blocks.
    net = getattr(torchvision.models, name)(weights=None, zero_init_residual=True)
    net.conv1 = nn.Conv2d(2, 64, kernel_size=7, stride=2, padding=3, bias=False)
    width = net.fc.in_features
    net.fc = nn.Identity()
    return net, width


class FlowEncoder(nn.Module):
    """E_o: flow ``(N, 2, S, S)`` in pixels per frame at S x S -> ``h^o`` ``(N, embed_dim)``."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        if config.flow_encoder == "cnn":
            self.backbone, width = _compact_cnn(config.cnn_channels)
        else:
            self.backbone, width = _torchvision_resnet(config.flow_encoder)
        self.to_embedding = nn.Linear(width, config.embed_dim)
        self.scale = config.flow_gain / config.input_size

    def forward(self, flow: torch.Tensor) -> torch.Tensor:
        return self.to_embedding(self.backbone(flow * self.scale))


class MusicEncoder(nn.Module):
    """E_m: raw windows ``(N, 2w+1, n_features)`` -> centre output ``h^m`` ``(N, embed_dim)``.

    The window is cut into ``(2w+1) / music_patch`` tokens of consecutive frames; the centre token
    (the one holding frame t) gives ``h^m``.

    ``feature_mean`` / ``feature_std`` ``(n_features,)`` are buffers set from the training set
    with :meth:`set_feature_stats`, so they travel with checkpoints and ONNX files.
    """

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.patch = config.music_patch
        self.window_norm = config.music_norm == "window"
        tokens = (2 * config.window + 1) // config.music_patch
        self.centre = tokens // 2
        self.register_buffer("feature_mean", torch.zeros(config.n_features))
        self.register_buffer("feature_std", torch.ones(config.n_features))
        self.embed = nn.Linear(config.n_features * config.music_patch, config.d_model)
        self.position = nn.Parameter(torch.randn(tokens, config.d_model) * 0.02)
        layer = nn.TransformerEncoderLayer(
            config.d_model,
            config.n_heads,
            config.ff_dim,
            config.dropout,
            activation="gelu",
            batch_first=True,
            norm_first=True,
        )
        self.transformer = nn.TransformerEncoder(
            layer, config.n_layers, norm=nn.LayerNorm(config.d_model), enable_nested_tensor=False
        )
        self.to_embedding = (
            nn.Identity() if config.d_model == config.embed_dim else nn.Linear(config.d_model, config.embed_dim)
        )

    def set_feature_stats(self, mean: np.ndarray, std: np.ndarray) -> None:
        """Stores per-column training-set statistics; ``mean``, ``std`` are ``(n_features,)``."""
        self.feature_mean.copy_(torch.as_tensor(mean, dtype=torch.float32))
        self.feature_std.copy_(torch.as_tensor(std, dtype=torch.float32))

    def forward(self, music: torch.Tensor) -> torch.Tensor:
        x = (music - self.feature_mean) / self.feature_std
        if self.window_norm:
            # Statistics over the window's frames (dim 1), column by column, in units of the
            # training-set std: written out, not torch.std, so the ONNX graph needs only basic ops.
            signal = x[..., SIGNAL_COLUMNS]
            centred = signal - signal.mean(dim=1, keepdim=True)
            spread = torch.sqrt((centred * centred).mean(dim=1, keepdim=True)).clamp_min(WINDOW_SPREAD_FLOOR)
            x = torch.cat([centred / spread, x[..., SIGNAL_COLUMNS.stop :]], dim=-1)
        x = x.reshape(x.shape[0], self.position.shape[0], -1)  # (N, tokens, patch * n_features)
        x = self.transformer(self.embed(x) + self.position)
        return self.to_embedding(x[:, self.centre])


class RewardModel(nn.Module):
    """Both encoders, both heads and the learnable InfoNCE temperature (a log logit scale)."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        self.flow_encoder = FlowEncoder(config)
        self.music_encoder = MusicEncoder(config)
        self.flow_head = _projection_head(config)
        self.music_head = _projection_head(config)
        self.logit_scale = nn.Parameter(torch.tensor(float(config.logit_scale_init)))

    def encode_flow(self, flow: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``flow (N, 2, S, S)`` -> ``(h^o, z^o)``, each ``(N, embed_dim)``."""
        h = self.flow_encoder(flow)
        return h, self.flow_head(h)

    def encode_music(self, music: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``music (N, 2w+1, n_features)`` -> ``(h^m, z^m)``, each ``(N, embed_dim)``."""
        h = self.music_encoder(music)
        return h, self.music_head(h)

    def temperature_scale(self) -> torch.Tensor:
        """exp(logit_scale), with the log clamped to ``[0, logit_scale_max]``."""
        return self.logit_scale.clamp(0.0, self.config.logit_scale_max).exp()


def build_model(config: ModelConfig) -> RewardModel:
    """A freshly initialised reward model for ``config``."""
    return RewardModel(config)


def parameter_count(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def describe(model: RewardModel) -> str:
    """One line: parameter counts of the two encoders (for logs and --help texts)."""
    flow = parameter_count(model.flow_encoder) + parameter_count(model.flow_head)
    music = parameter_count(model.music_encoder) + parameter_count(model.music_head)
    return f"flow side {flow / 1e6:.2f} M params, music side {music / 1e6:.2f} M params"


def music_stats(features: list[np.ndarray], min_std: float = 1e-3) -> tuple[np.ndarray, np.ndarray]:
    """Per-column mean and std ``(n_features,)`` over all rows of the given ``(T_i, n)`` arrays.

    The std is floored at ``min_std`` so a constant column (silence, a beat column that never
    fires) does not blow up.
    """
    rows = np.concatenate([np.asarray(f, dtype=np.float64) for f in features], axis=0)
    mean = rows.mean(axis=0)
    std = np.maximum(rows.std(axis=0), min_std)
    if not np.all(np.isfinite(mean)) or not math.isfinite(float(std.max())):
        raise ValueError("music features contain non-finite values")
    return mean.astype(np.float32), std.astype(np.float32)
