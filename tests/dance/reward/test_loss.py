import math

import torch

from dance.reward.loss import info_nce, same_moment_mask


def test_matched_well_separated_pairs_give_a_loss_near_zero():
    # One-hot embeddings: cos = 1 on the diagonal, 0 elsewhere. With scale s each row's loss is
    # log(1 + (N-1) e^-s); at s = 100 that is ~ 1e-42.
    z = torch.eye(8) * 3.0
    assert info_nce(z, z.clone(), 100.0).item() < 1e-6
    expected = math.log(1 + 7 * math.exp(-10.0))
    assert abs(info_nce(z, z.clone(), 10.0).item() - expected) < 1e-6


def test_random_embeddings_give_a_loss_near_log_n():
    # Independent random 512-d vectors are nearly orthogonal, so at scale 1 all logits are ~0.
    generator = torch.Generator().manual_seed(0)
    a, b = torch.randn(64, 512, generator=generator), torch.randn(64, 512, generator=generator)
    assert abs(info_nce(a, b, 1.0).item() - math.log(64)) < 0.02


def test_ignored_pairs_leave_both_softmaxes():
    # Rows 0 and 1 are the same music moment: with their pair ignored, a batch of 3 in which 0 and 1
    # look identical is as good as a batch of 2 well-separated pairs plus one.
    z_music = torch.tensor([[1.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    z_flow = z_music.clone()
    ignore = torch.zeros(3, 3, dtype=torch.bool)
    ignore[0, 1] = ignore[1, 0] = True
    scale = 20.0
    without = info_nce(z_flow, z_music, scale).item()
    with_mask = info_nce(z_flow, z_music, scale, ignore=ignore).item()
    assert abs(without - (2 / 3) * math.log(2)) < 1e-3  # rows 0, 1 each split between two equals
    assert with_mask < 1e-6


def test_same_moment_mask_marks_close_frames_of_the_same_music():
    ids = torch.tensor([0, 0, 0, 1])
    frames = torch.tensor([10, 12, 20, 10])
    mask = same_moment_mask(ids, frames, tolerance=3)
    assert mask.tolist() == [
        [True, True, False, False],
        [True, True, False, False],
        [False, False, True, False],
        [False, False, False, True],
    ]
