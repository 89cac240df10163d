"""RAFT plumbing with weights the test creates: no pretrained weights can be downloaded here."""

import numpy as np
import pytest
import torch
from torchvision.models.optical_flow import raft_large, raft_small

from dance.flow import FlowError, get_backend
from dance.flow.raft import padded_size


@pytest.fixture(scope="module")
def weights_file(tmp_path_factory):
    torch.manual_seed(0)
    net = raft_small(weights=None).eval()
    path = tmp_path_factory.mktemp("raft") / "raft_small.pt"
    torch.save(net.state_dict(), path)
    return path, net


def _frames(n, h, w, seed=0):
    return np.random.default_rng(seed).integers(0, 256, (n, h, w, 3), dtype=np.uint8)


def test_refuses_to_start_without_weights():
    with pytest.raises(FlowError, match="weights=PATH"):
        get_backend("raft")


def test_missing_or_foreign_weights_are_clear_errors(tmp_path):
    with pytest.raises(FlowError, match="does not exist"):
        get_backend("raft", weights=tmp_path / "nope.pt")
    large = tmp_path / "large.pt"
    torch.save(raft_large(weights=None).state_dict(), large)
    with pytest.raises(FlowError, match="do not fit raft_small"):
        get_backend("raft", model="raft_small", weights=large)


def test_padded_size():
    assert [padded_size(s) for s in (1, 64, 128, 129, 136, 137)] == [128, 128, 128, 136, 136, 144]


def test_loaded_weights_match_the_direct_model(weights_file):
    path, net = weights_file
    backend = get_backend("raft", weights=path, device="cpu", num_flow_updates=2)
    a, b = _frames(1, 128, 128, 1), _frames(1, 128, 128, 2)
    # Second method: the torchvision model called by hand, input scaled to [-1, 1].
    to_t = lambda x: torch.from_numpy(x).permute(0, 3, 1, 2).float() / 127.5 - 1.0
    with torch.inference_mode():
        expected = net(to_t(a), to_t(b), num_flow_updates=2)[-1].numpy()
    got = backend.estimate(a, b)
    assert got.dtype == np.float32 and got.shape == (1, 2, 128, 128)
    np.testing.assert_allclose(got, expected, atol=1e-4)


def test_odd_sizes_are_padded_and_cropped_back_and_batching_is_consistent(weights_file):
    path, _ = weights_file
    a, b = _frames(3, 37, 45, 3), _frames(3, 37, 45, 4)
    batched = get_backend("raft", weights=path, device="cpu", batch_size=2, num_flow_updates=2)
    single = get_backend("raft", weights=path, device="cpu", batch_size=1, num_flow_updates=2)
    flow = batched.estimate(a, b)
    assert flow.shape == (3, 2, 37, 45) and flow.dtype == np.float32
    assert np.isfinite(flow).all()
    np.testing.assert_allclose(flow, single.estimate(a, b), atol=1e-4)
