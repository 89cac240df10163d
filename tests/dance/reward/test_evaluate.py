import json

import numpy as np
import pytest

from dance.data.store import Store
from dance.music import FEATURE_VERSION, MusicFeatures
from dance.reward import evaluate as evaluation
from dance.reward.dataset import PairSource
from dance.reward.evaluate import EvalConfig, evaluate, paired_auc

SIZE, WINDOW, FRAMES, BPM = 16, 4, 600, 120.0
FREQUENCIES = np.array([1 / 7.0, 1 / 23.0, 1 / 61.0, 1 / 157.0])


def _write_coded_store(root):
    """A store in the documented layout whose flow row t is the constant field (t, song) and whose
    music row t starts with (t, song), so an encoder can read both back exactly."""
    videos, music = [], {}
    for song in range(4):
        music_id = f"mBR{song}"
        flow = np.zeros((FRAMES, 2, SIZE, SIZE), np.float16)
        flow[:, 0] = np.arange(FRAMES)[:, None, None]
        flow[:, 1] = song
        (root / "flows").mkdir(parents=True, exist_ok=True)
        np.save(root / "flows" / f"v{song}.npy", flow)
        features = np.zeros((FRAMES, 35), np.float32)
        features[:, 0], features[:, 1] = np.arange(FRAMES), song
        MusicFeatures(features, np.arange(0, FRAMES, 30), np.arange(0, FRAMES, 30), BPM).save(root / "music" / f"{music_id}.npz")
        videos.append({"video_id": f"v{song}", "music_id": music_id, "split": "test", "frames": FRAMES, "height": SIZE,
                       "width": SIZE, "flow": f"flows/v{song}.npy", "joints": None})  # fmt: skip
        music[music_id] = {"path": f"music/{music_id}.npz", "split": "test"}
    manifest = {"feature_version": FEATURE_VERSION, "backend": "dis", "fps": 60, "short_side": SIZE, "source": "coded",
                "videos": videos, "music": music}  # fmt: skip
    (root / "manifest.json").write_text(json.dumps(manifest))
    return Store(root)


def _code(t, song):
    """Unit vectors whose dot product is 1 only for the same (t, song) and lower otherwise."""
    phase = 2 * np.pi * t[:, None] * FREQUENCIES
    return np.concatenate([np.cos(phase), np.sin(phase), 4.0 * np.eye(4)[song.astype(int)]], axis=1)


class OracleEncoders:
    """Reads frame and song back from the coded store: the perfect reward model."""

    window, input_size, feature_version = WINDOW, SIZE, FEATURE_VERSION

    def flow_z(self, flow):
        return _code(np.rint(flow[:, 0].mean(axis=(1, 2))), np.rint(flow[:, 1].mean(axis=(1, 2))))

    def music_z(self, music):
        centre = music[:, WINDOW]
        return _code(centre[:, 0], centre[:, 1])


class BlindEncoders(OracleEncoders):
    """Gives every flow the same embedding: all candidates tie."""

    def flow_z(self, flow):
        return np.ones((len(flow), 12))

    def music_z(self, music):
        return np.ones((len(music), 12))


@pytest.fixture(scope="module")
def coded_source(tmp_path_factory):
    return PairSource(_write_coded_store(tmp_path_factory.mktemp("coded")), "test")


def test_a_perfect_model_scores_perfectly(coded_source):
    results = evaluate(OracleEncoders(), coded_source, EvalConfig(anchors=300, candidates=16, seed=0))
    assert results["timing"]["auc"] == 1.0
    assert all(entry["auc"] == 1.0 for entry in results["timing"]["by_shift"].values())
    assert list(results["timing"]["by_shift"]) == ["0.5 beat", "1 beat", "1.5 beat", "2 beat"]
    assert results["retrieval"]["top1"] == 1.0 and results["retrieval"]["top5"] == 1.0
    assert results["retrieval"]["chance_top1"] == 1 / 16 and results["retrieval"]["chance_top5"] == 5 / 16
    assert results["similarity"]["aligned"] == pytest.approx(1.0)
    assert results["similarity"]["other_song"] < 0.9 and results["similarity"]["shifted"] < 1.0


def test_a_model_that_cannot_tell_pairs_apart_scores_ties(coded_source):
    # All similarities equal: paired AUC is exactly one half and the true window never wins a tie.
    results = evaluate(BlindEncoders(), coded_source, EvalConfig(anchors=100, seed=0))
    assert results["timing"]["auc"] == 0.5
    assert results["retrieval"]["top1"] == 0.0


def test_shifts_are_whole_multiples_of_half_a_beat_inside_the_clip(coded_source):
    # 120 BPM at 60 FPS: a beat is 30 frames.
    rng = np.random.default_rng(0)
    clips = np.zeros(200, dtype=np.int64)
    frames = rng.integers(1, FRAMES, size=200)
    shifted, usable = evaluation._shifts(coded_source, clips, frames, np.full(200, 1.5), rng)
    assert usable.all() and np.all(np.abs(shifted - frames) == 45)
    assert shifted.min() >= 1 and shifted.max() < FRAMES


def test_paired_auc_counts_wins_and_half_ties():
    assert paired_auc(np.array([1.0, 2.0, 3.0, 0.0]), np.array([0.0, 2.0, 1.0, 1.0])) == pytest.approx((1 + 0.5 + 1 + 0) / 4)
