import dataclasses

import numpy as np
import torch
from torch import nn

from dance.reward.checkpoint import Checkpoint, load_checkpoint, save_checkpoint
from dance.reward.config import load_config
from dance.reward.model import build_model, music_stats


def test_paper_config_is_the_papers_model():
    config = load_config("paper").model
    model = build_model(config)
    backbone = model.flow_encoder.backbone
    assert type(backbone).__name__ == "ResNet" and len(backbone.layer3) == 6  # ResNet-50: 3-4-6-3 blocks
    assert backbone.conv1.in_channels == 2
    assert config.input_size == 224 and config.window == 60 and config.music_patch == 1
    layers = model.music_encoder.transformer.layers
    assert len(layers) == 4 and layers[0].self_attn.embed_dim == 512 and layers[0].self_attn.num_heads == 8
    for head in (model.flow_head, model.music_head):
        assert [type(m) for m in head] == [nn.Linear, nn.GELU, nn.Linear]
    with torch.no_grad():
        h, z = model.eval().encode_flow(torch.zeros(2, 2, 224, 224))
        assert h.shape == z.shape == (2, 512)
        h, z = model.encode_music(torch.zeros(3, 121, 35))
        assert h.shape == z.shape == (3, 512)


def test_small_model_gives_512_d_h_and_z():
    model = build_model(load_config("small").model).eval()
    with torch.no_grad():
        assert all(t.shape == (4, 512) for t in model.encode_flow(torch.randn(4, 2, 64, 64)))
        assert all(t.shape == (4, 512) for t in model.encode_music(torch.randn(4, 121, 35)))


def test_flow_is_normalised_to_fractions_of_the_frame_times_the_gain():
    config = load_config("small").model
    torch.manual_seed(0)
    model = build_model(config).eval()
    unit = build_model(dataclasses.replace(config, flow_gain=float(config.input_size))).eval()
    unit.load_state_dict(model.state_dict())
    flow = torch.randn(2, 2, 64, 64)
    with torch.no_grad():
        # The unit model divides by S and multiplies by S: identity. Feeding it flow * gain / S
        # must give what the real model gives on the raw flow.
        want = unit.encode_flow(flow * config.flow_gain / config.input_size)[0]
        torch.testing.assert_close(model.encode_flow(flow)[0], want)


def test_h_m_is_the_output_at_the_window_centre():
    # Per-column standardisation only, with its identity statistics: the window goes in as it is.
    config = dataclasses.replace(load_config("small").model, music_norm="dataset")
    torch.manual_seed(0)
    encoder = build_model(config).music_encoder.eval()
    window = torch.randn(1, 121, 35)
    with torch.no_grad():
        tokens = encoder.transformer(encoder.embed(window.reshape(1, 11, -1)) + encoder.position)
        torch.testing.assert_close(encoder(window), encoder.to_embedding(tokens[:, 5]))


def test_music_stats_are_per_column_over_all_tracks():
    a = np.array([[0.0, 1.0], [2.0, 1.0]])
    b = np.array([[4.0, 1.0]])
    mean, std = music_stats([a, b])
    np.testing.assert_allclose(mean, [2.0, 1.0])
    np.testing.assert_allclose(std, [np.sqrt(8 / 3), 1e-3], rtol=1e-6)  # constant column: floored


def test_checkpoint_round_trip_keeps_weights_config_and_provenance(tmp_path):
    config = load_config("small")
    model = build_model(config.model)
    model.music_encoder.set_feature_stats(np.arange(35), np.ones(35) * 2)
    save_checkpoint(tmp_path / "c.pt", Checkpoint(config, model, 7, "aist35-v1", "abc"))
    loaded = load_checkpoint(tmp_path / "c.pt")
    assert loaded.config == config and loaded.step == 7 and loaded.manifest_hash == "abc"
    for a, b in zip(model.state_dict().values(), loaded.model.state_dict().values()):
        assert torch.equal(a, b)


def test_window_norm_standardises_each_signal_column_within_its_window():
    config = dataclasses.replace(load_config("small").model, music_norm="window")
    torch.manual_seed(0)
    windowed = build_model(config).music_encoder.eval()
    plain = build_model(dataclasses.replace(config, music_norm="dataset")).music_encoder.eval()
    plain.load_state_dict(windowed.state_dict())
    rng = np.random.default_rng(0)
    mean, std = rng.normal(size=35).astype(np.float32), rng.uniform(0.5, 2, 35).astype(np.float32)
    for encoder in (windowed, plain):
        encoder.set_feature_stats(mean, std)
    raw = rng.normal(size=(3, 121, 35)).astype(np.float32) * std + mean
    raw[..., 33:] = rng.random((3, 121, 2)) < 0.1  # onset peaks and beats are 0/1 events
    raw[2, :, 5] = mean[5] + 0.01 * std[5] * np.sin(np.arange(121))  # a near-constant column hits the floor
    # By hand: columns 0-32 of each window to zero mean and unit RMS over its 121 frames in units of
    # the training std, the RMS taken as at least 0.25; the event columns as in dataset mode.
    z = (raw - mean) / std
    signal = z[..., :33] - z[..., :33].mean(axis=1, keepdims=True)
    rms = np.maximum(np.sqrt((signal**2).mean(axis=1, keepdims=True)), 0.25)
    expected = np.concatenate([signal / rms, z[..., 33:]], axis=-1)
    # A dataset-mode encoder with identity statistics fed that input is the window-mode encoder.
    plain.set_feature_stats(np.zeros(35), np.ones(35))
    with torch.no_grad():
        want = plain(torch.from_numpy(expected))
        torch.testing.assert_close(windowed(torch.from_numpy(raw)), want, atol=1e-5, rtol=1e-4)
        # So a song's level and timbre drop out: louder onsets, shifted MFCC, scaled chroma.
        louder = raw.copy()
        louder[..., 0] = 3 * louder[..., 0] + 1
        louder[..., 1:21] += 2.0
        louder[..., 21:33] *= 1.5
        torch.testing.assert_close(windowed(torch.from_numpy(louder[:2])), windowed(torch.from_numpy(raw[:2])), atol=1e-4, rtol=1e-4)
