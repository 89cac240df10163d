"""The in-process reward model against the reward service running the same ONNX files: same
tracks, same embeddings, same similarities; and the errors a caller can act on."""

import numpy as np
import pytest

from clients.rl.envs.cartpole import draw_cartpole
from clients.rl.local_reward import LocalRewardModel
from clients.rl.music_library import MusicLibrary, audio_files
from flowdance_client import ServiceError


def cartpole_pairs(n: int, size: int = 48) -> np.ndarray:
    """(n, 2, size, size, 3) frame pairs of a cart moving and a pole turning by different amounts."""
    pairs = []
    for i in range(n):
        a = draw_cartpole(0.1 * i - 0.5, 0.3 * i, 1.0, size, size)
        b = draw_cartpole(0.1 * i - 0.5 + 0.05 * (i % 3), 0.3 * i + 0.2 * (i % 4), 1.0, size, size)
        pairs.append(np.stack([a, b]))
    return np.stack(pairs)


@pytest.fixture(scope="module")
def local(model_dir):
    with LocalRewardModel(model_dir) as model:
        yield model


def test_tracks_match_the_service(local, reward_client, music_dir):
    song = audio_files(music_dir)[0]
    mine, theirs = local.register_track(song), reward_client.register_track(song)
    assert mine.track_id == theirs.track_id and mine.frames == theirs.frames
    assert mine.bpm == pytest.approx(theirs.bpm)
    np.testing.assert_array_equal(mine.beats, theirs.beats)
    np.testing.assert_allclose(local.track_embeddings(mine.track_id), reward_client.track_embeddings(theirs.track_id), atol=1e-5)


def test_rewards_match_the_service(local, reward_client, music_dir):
    song = audio_files(music_dir)[0]
    tid = local.register_track(song).track_id
    reward_client.register_track(song)
    pairs = cartpole_pairs(6)
    frames = [0, 5, 17, 40, 41, 99]
    mine = local.reward(frames=pairs, track_ids=[tid] * 6, track_frames=frames, return_embeddings=True)
    theirs = reward_client.reward(frames=pairs, track_ids=[tid] * 6, track_frames=frames, return_embeddings=True)
    np.testing.assert_allclose(mine.similarity, theirs.similarity, atol=1e-5)
    np.testing.assert_allclose(mine.z_flow, theirs.z_flow, atol=1e-5)
    # The similarities differ between items: the check above is not one constant compared with itself.
    assert np.ptp(mine.similarity) > 1e-3
    # Cosine of the returned embeddings, worked out here.
    cos = np.sum(mine.z_flow * mine.z_music, 1) / np.linalg.norm(mine.z_flow, axis=1) / np.linalg.norm(mine.z_music, axis=1)
    np.testing.assert_allclose(mine.similarity, cos, atol=1e-6)


def test_the_music_library_registers_through_it(local, music_dir):
    library = MusicLibrary.register(local, audio_files(music_dir), progress=False)
    assert library.embedding_dim == local.encoders.info.embed_dim
    assert all(track.frames > 0 for track in library.tracks.values())


def test_errors_name_the_problem(local, music_dir, tmp_path):
    with pytest.raises(ServiceError, match="unknown track_id"):
        local.reward(frames=cartpole_pairs(1), track_ids=["nope"], track_frames=[0])
    tid = local.register_track(audio_files(music_dir)[0]).track_id
    with pytest.raises(ServiceError, match="outside track"):
        local.reward(frames=cartpole_pairs(1), track_ids=[tid], track_frames=[10**7])
    bad = tmp_path / "bad.wav"
    bad.write_bytes(b"not audio")
    with pytest.raises(ServiceError, match="bad.wav"):
        local.register_track(bad)
    with pytest.raises(ServiceError, match="cannot load the reward model"):
        LocalRewardModel(tmp_path)
