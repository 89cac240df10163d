import numpy as np
import pytest
import torch

from dance.reward.preprocess import _resize, needs_resize, prepare_flow, random_crop_flow


def test_whole_frame_resize_rescales_x_by_width_and_y_by_height():
    # A uniform motion of (4, 2) px/frame on a 40x80 frame is (4 * 16/80, 2 * 16/40) at 16x16.
    flow = np.zeros((3, 2, 40, 80), np.float16)
    flow[:, 0], flow[:, 1] = 4.0, 2.0
    out = prepare_flow(flow, 16)
    assert out.shape == (3, 2, 16, 16) and out.dtype == np.float32
    np.testing.assert_allclose(out[:, 0], 0.8, atol=1e-6)
    np.testing.assert_allclose(out[:, 1], 0.8, atol=1e-6)


def test_resize_keeps_where_the_motion_is():
    # Motion only in the top-left quadrant stays in the top-left quadrant (no transposed axes).
    flow = np.zeros((1, 2, 64, 32), np.float32)
    flow[0, 0, :32, :16] = 1.0
    out = prepare_flow(flow, 8)[0, 0]
    assert out[:3, :3].min() > 0.2 and out[5:, :].max() < 1e-6 and out[:, 5:].max() < 1e-6


def test_random_crop_resizes_the_crop_and_rescales_by_its_size():
    # crop_min = crop_max = 0.5 on 40x80 gives a 20x40 crop: x scaled by 16/40, y by 16/20.
    flow = np.zeros((5, 2, 40, 80), np.float32)
    flow[:, 0], flow[:, 1] = 5.0, 1.0
    out = random_crop_flow(flow, 16, np.random.default_rng(0), 0.5, 0.5).numpy()
    assert out.shape == (5, 2, 16, 16)
    np.testing.assert_allclose(out[:, 0], 2.0, atol=1e-5)
    np.testing.assert_allclose(out[:, 1], 0.8, atol=1e-5)


def test_random_crops_differ_between_samples():
    flow = np.broadcast_to(np.arange(64, dtype=np.float32)[None, None, None, :], (6, 2, 64, 64)).copy()
    out = random_crop_flow(flow, 8, np.random.default_rng(1), 0.5, 0.9).numpy()
    assert len({round(float(o.mean()), 3) for o in out}) > 1


def test_bad_flow_shape_is_rejected():
    with pytest.raises(ValueError, match=r"\(N, 2, H, W\)"):
        prepare_flow(np.zeros((2, 3, 8, 8)), 4)


def test_flow_at_the_model_size_skips_the_resize_with_the_same_bits():
    """prepare_flow's shortcut for flows already at the model's size gives what torch's antialiased
    resize to that size gives (the identity), bit for bit, for numpy and torch inputs."""
    flow = (np.random.default_rng(0).normal(size=(3, 2, 32, 32)) * 7).astype(np.float64)
    with torch.no_grad():
        resized = _resize(torch.as_tensor(flow).float(), 32).numpy()
    for given in (flow, torch.as_tensor(flow)):
        assert not needs_resize(given, 32) and needs_resize(given, 31)
        out = prepare_flow(given, 32)
        assert out.dtype == np.float32 and out.flags.c_contiguous
        np.testing.assert_array_equal(out, resized)
        np.testing.assert_array_equal(out, flow.astype(np.float32))
    with pytest.raises(ValueError, match=r"\(N, 2, H, W\)"):
        prepare_flow(np.zeros((3, 3, 32, 32)), 32)
