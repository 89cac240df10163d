import re

import httpx
import numpy as np
import pytest
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

import clients.rl.envs as envs
from clients.rl.music_library import MusicLibrary, MusicLibraryError, audio_files
from clients.rl.reward_wrapper import DanceRewardVecEnv
from flowdance_client import FlowClient

FRAME = 32
N_ENVS = 3


def requests_served(url: str, endpoint: str, method: str = "POST") -> float:
    """Requests (``method`` WS: WebSocket messages) answered 200 on ``endpoint``, read from the
    service's Prometheus /metrics."""
    text = httpx.get(f"{url}/metrics").text
    pattern = rf'^flowdance_requests_total\{{endpoint="{re.escape(endpoint)}",method="{method}",status="200"\}} (\S+)$'
    match = re.search(pattern, text, flags=re.M)
    return float(match.group(1)) if match else 0.0


@pytest.fixture(scope="module")
def library(reward_url, music_dir):
    from flowdance_client import RewardClient

    with RewardClient(reward_url) as client:
        return MusicLibrary.register(client, audio_files(music_dir), progress=False)


def make_venv(library, n_envs=N_ENVS, vec_cls=DummyVecEnv):
    tracks = library.episodes()
    return vec_cls([lambda: envs.make_dance_env("cartpole", tracks=tracks, frame_size=FRAME, max_steps=200)] * n_envs)


def test_library_registers_every_song_once_with_its_embeddings(library, music_dir):
    assert sorted(t.path.name for t in library.tracks.values()) == ["mBR0.wav", "mPO1.wav"]
    for track in library.tracks.values():
        # 6 s at 30720 Hz, hop 512: 184320 // 512 + 1 = 361 music frames.
        assert track.frames == 361 and track.embeddings.shape == (361, 512)
    assert library.embedding_dim == 512
    assert sorted(frames for _, frames in library.episodes()) == [361, 361]


def test_library_refuses_a_folder_without_audio(tmp_path):
    with pytest.raises(MusicLibraryError, match="no audio files"):
        audio_files(tmp_path)
    with pytest.raises(MusicLibraryError, match="does not exist"):
        audio_files(tmp_path / "missing")


@pytest.mark.parametrize("streams", [True, False], ids=["frame streams", "frame pairs"])
def test_one_request_per_step_and_rewards_are_the_service_answer_plus_penalties(library, reward_url, reward_client, streams):
    venv = DanceRewardVecEnv(make_venv(library), reward_client, library, streams=streams)
    # A message per step on the service's WebSocket: frame streams to /streams/ws, frame pairs to /reward/ws.
    route = "/streams/ws" if streams else "/reward/ws"
    obs = venv.reset()
    assert obs.shape == (N_ENVS, 512 + 5) and obs.dtype == np.float32
    previous = np.stack([info["frame"] for info in venv.venv.reset_infos])
    before = requests_served(reward_url, route, "WS")
    steps = 6
    for step in range(steps):
        actions = np.array([step % 2, 1, 0])
        obs, rewards, dones, infos = venv.step(actions)
        assert not dones.any()
        frames = np.stack([info["frame"] for info in infos])
        track_ids = [info["track_id"] for info in infos]
        music_frames = [info["music_frame"] for info in infos]
        # A second opinion from the service on the same pairs, asked outside the wrapper.
        answer = reward_client.reward(frames=np.stack([previous, frames], 1), track_ids=track_ids, track_frames=music_frames).similarity
        scale = np.array([info["reward_scale"] for info in infos])
        np.testing.assert_allclose(rewards, scale * (answer + 1) / 2, rtol=1e-5, atol=1e-6)
        for i, info in enumerate(infos):
            assert info["dance"]["similarity"] == pytest.approx(answer[i], abs=1e-6)
            np.testing.assert_array_equal(obs[i, :512], library.tracks[track_ids[i]].embeddings[music_frames[i]])
            np.testing.assert_array_equal(obs[i, 512:], venv.venv.envs[i].unwrapped._observation())
        previous = frames
    # The wrapper's messages (the test's own second opinions went over POST /reward).
    assert requests_served(reward_url, route, "WS") - before == steps


def test_leaving_the_view_costs_one_and_the_next_episode_starts_with_its_own_music(library, reward_client):
    venv = DanceRewardVecEnv(make_venv(library, n_envs=2), reward_client, library)
    venv.reset()
    venv.venv.envs[0].unwrapped._physics.state = np.array([2.39, 5.0, 0.0, 0.0])  # about to leave on the right
    obs, rewards, dones, infos = venv.step(np.array([1, 0]))
    assert dones.tolist() == [True, False]
    assert rewards[0] == pytest.approx(-1.0)  # scale 0 outside the view: only the penalty is left
    assert infos[0]["dance"]["penalty"] == -1.0
    terminal = infos[0]["terminal_observation"]
    assert terminal.shape == (512 + 5,) and terminal[512] > 2.4
    restart = venv.venv.reset_infos[0]
    np.testing.assert_array_equal(obs[0, :512], library.tracks[restart["track_id"]].embeddings[restart["music_frame"]])
    assert abs(obs[0, 512]) < 0.1  # the new episode's cart is back at the centre
    # The next step's reward is that of (the new episode's first frame, its next frame), not of
    # the terminal frame: the frame stream restarted with the episode.
    first = np.stack([venv.venv.reset_infos[0]["frame"], infos[1]["frame"]])
    obs, rewards, dones, infos = venv.step(np.array([1, 0]))
    frames = np.stack([info["frame"] for info in infos])
    answer = reward_client.reward(frames=np.stack([first, frames], 1), track_ids=[i["track_id"] for i in infos], track_frames=[i["music_frame"] for i in infos]).similarity
    np.testing.assert_allclose([info["dance"]["similarity"] for info in infos], answer, atol=1e-6)


def test_subprocess_envs_with_one_client_in_the_main_process(library, reward_url, reward_client):
    venv = DanceRewardVecEnv(make_venv(library, n_envs=2, vec_cls=SubprocVecEnv), reward_client, library)
    try:
        venv.reset()
        before = requests_served(reward_url, "/streams/ws", "WS")
        for _ in range(4):
            obs, rewards, dones, infos = venv.step(np.array([0, 1]))
        assert requests_served(reward_url, "/streams/ws", "WS") - before == 4
        assert obs.shape == (2, 517) and np.isfinite(rewards).all()
    finally:
        venv.close()


def test_with_a_flow_client_the_flow_service_computes_flow_once_per_step(library, reward_url, flow_url, reward_client):
    with FlowClient(flow_url) as flow_client:
        venv = DanceRewardVecEnv(make_venv(library, n_envs=2), reward_client, library, flow_client=flow_client)
        venv.reset()
        previous = np.stack([info["frame"] for info in venv.venv.reset_infos])
        flows_before, rewards_before = requests_served(flow_url, "/flow"), requests_served(reward_url, "/reward/ws", "WS")
        obs, rewards, dones, infos = venv.step(np.array([0, 1]))
        assert requests_served(flow_url, "/flow") - flows_before == 1
        assert requests_served(reward_url, "/reward/ws", "WS") - rewards_before == 1
        frames = np.stack([info["frame"] for info in infos])
        flows = flow_client.flow(previous, frames)
        answer = reward_client.reward(
            flows=flows, track_ids=[i["track_id"] for i in infos], track_frames=[i["music_frame"] for i in infos]
        ).similarity
        scale = np.array([info["reward_scale"] for info in infos])
        np.testing.assert_allclose(rewards, scale * (answer + 1) / 2, rtol=1e-5, atol=1e-6)
