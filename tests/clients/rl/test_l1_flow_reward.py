import json
import re

import httpx
import numpy as np
import pytest
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import DummyVecEnv

import clients.rl.envs as envs
from clients.rl.l1_flow_reward import RawMusicPolicy, l1_flow_distance, make_l1_flow_wrapper
from clients.rl.music_library import MusicLibrary, audio_files
from dance.data.store import Store
from dance.music import MusicFeatures
from flowdance_client import FlowClient, RewardClient

FRAME = 32
STORED_H, STORED_W = 16, 24
VIDEO_FRAMES = {"mBR0": 40, "mPO1": 60}  # shorter than the 361-frame songs
MUSIC_FRAMES = 361


def human_flow_at(t):
    """The stored human flow of frame t (uniform): x = 0.1 t, y = -0.05 t px/frame at 24x16."""
    return 0.1 * t, -0.05 * t


def write_store(root, videos=VIDEO_FRAMES):
    """A store in the extracted layout (internals.md) whose flows and music are known by hand:
    music column 0 is the frame index, so an observation says which music frame it is at."""
    entries, music = [], {}
    for music_id, frames in videos.items():
        video_id = f"g{music_id[1:3]}_sBM_c01_d01_{music_id}_ch01"
        flow = np.zeros((frames, 2, STORED_H, STORED_W), dtype=np.float16)
        for t in range(frames):
            flow[t, 0], flow[t, 1] = human_flow_at(t)
        (root / "flows").mkdir(parents=True, exist_ok=True)
        np.save(root / "flows" / f"{video_id}.npy", flow)
        entries.append({"video_id": video_id, "music_id": music_id, "split": "train", "frames": frames, "height": STORED_H,
                        "width": STORED_W, "flow": f"flows/{video_id}.npy", "joints": None})
        features = np.random.default_rng(0).normal(size=(MUSIC_FRAMES, 35)).astype(np.float32)
        features[:, 0] = np.arange(MUSIC_FRAMES)
        MusicFeatures(features, np.array([30, 75]), np.array([30]), 80.0).save(root / "music" / f"{music_id}.npz")
        music[music_id] = {"path": f"music/{music_id}.npz", "split": "train", "frames": MUSIC_FRAMES, "bpm": 80.0}
    manifest = {"feature_version": "aist35-v1", "backend": "dis", "fps": 60, "short_side": STORED_H, "source": "hand-made",
                "videos": entries, "music": music, "skipped": [], "backend_options": {}}
    (root / "manifest.json").write_text(json.dumps(manifest))
    return Store(root)


def flow_requests(url):
    text = httpx.get(f"{url}/metrics").text
    match = re.search(r'^flowdance_requests_total\{endpoint="/flow",method="POST",status="200"\} (\S+)$', text, flags=re.M)
    return float(match.group(1)) if match else 0.0


@pytest.fixture(scope="module")
def library(reward_url, music_dir):
    with RewardClient(reward_url) as client:
        return MusicLibrary.register(client, audio_files(music_dir), progress=False)


@pytest.fixture
def flow_client(flow_url):
    with FlowClient(flow_url) as client:
        yield client


def make_wrapper(library, flow_client, store, n_envs=2, seed=0, env_id="cartpole"):
    tracks = library.episodes()
    venv = DummyVecEnv([lambda: envs.make_dance_env(env_id, tracks=tracks, frame_size=FRAME, max_steps=200)] * n_envs)
    venv.seed(seed)
    return make_l1_flow_wrapper(venv, flow_client, store, library, seed=seed)


def test_l1_distance_is_zero_for_identical_flows_and_grows_with_the_difference():
    rng = np.random.default_rng(0)
    flow = rng.normal(size=(3, 2, 4, 5)).astype(np.float32)
    np.testing.assert_array_equal(l1_flow_distance(flow, flow), np.zeros(3))
    zero = np.zeros((1, 2, 2, 2))
    one_x = zero.copy()
    one_x[:, 0] = 1.0
    assert l1_flow_distance(zero, one_x)[0] == pytest.approx(1.0)  # |1| + |0| on every pixel
    one_pixel = zero.copy()
    one_pixel[0, :, 0, 1] = (1.0, -2.0)
    assert l1_flow_distance(zero, one_pixel)[0] == pytest.approx(0.75)  # (1 + 2) / 4 pixels
    distances = [l1_flow_distance(flow, flow + k * one_x[:, :, :1, :1])[0] for k in (0.5, 1.0, 2.0)]
    assert distances == pytest.approx([0.5, 1.0, 2.0])
    with pytest.raises(ValueError, match="same shape"):
        l1_flow_distance(zero, np.zeros((1, 2, 3, 3)))


def test_reward_is_minus_l1_to_the_human_flow_at_the_same_music_frame(library, flow_client, flow_url, tmp_path):
    venv = make_wrapper(library, flow_client, write_store(tmp_path))
    obs = venv.reset()
    assert obs.shape == (2, 35 + 5)
    previous, previous_done = None, np.zeros(2, dtype=bool)
    rng = np.random.default_rng(1)
    checked = 0
    for _ in range(8):
        before = flow_requests(flow_url)
        obs, rewards, dones, infos = venv.step(rng.integers(2, size=2))
        assert flow_requests(flow_url) == before + 1  # one batched flow request for both envs
        frames = np.stack([info["frame"] for info in infos])
        if previous is not None:
            agent = flow_client.flow(previous, frames)
            for i, info in enumerate(infos):
                if previous_done[i]:
                    continue
                # The 24x16 human flow resized to 32x32: x scaled by 32/24, y by 32/16.
                hx, hy = human_flow_at(info["music_frame"])
                expected = -np.mean(np.abs(agent[i, 0] - hx * FRAME / STORED_W) + np.abs(agent[i, 1] - hy * FRAME / STORED_H)) + info["penalty"]
                assert rewards[i] == pytest.approx(expected, abs=2e-3)
                assert info["l1_flow"]["distance"] == pytest.approx(info["penalty"] - rewards[i], abs=1e-5)
                checked += 1
        for i, info in enumerate(infos):
            if not dones[i]:
                assert obs[i, 0] == info["music_frame"]  # the raw music feature row of the music frame
        previous, previous_done = frames, dones
    assert checked >= 10


def test_episodes_end_with_the_human_video(library, flow_client, tmp_path):
    venv = make_wrapper(library, flow_client, write_store(tmp_path), n_envs=3, seed=4)
    last_frame = {track_id: VIDEO_FRAMES[track.path.stem] - 1 for track_id, track in library.tracks.items()}
    obs = venv.reset()
    truncations = 0
    for _ in range(150):
        frame_before = obs[:, 0].copy()
        obs, _, dones, infos = venv.step(np.ones(3, dtype=int) * (np.arange(3) % 2))
        for i, info in enumerate(infos):
            assert info["music_frame"] == frame_before[i] + 1  # one music frame per step, from where it was
            assert info["music_frame"] <= last_frame[info["track_id"]]
            if dones[i]:
                truncated = info.get("TimeLimit.truncated", False)
                assert truncated == (info["music_frame"] == last_frame[info["track_id"]])
                truncations += truncated
                assert info["terminal_observation"][0] == info["music_frame"]
            else:
                assert obs[i, 0] == info["music_frame"]
    assert truncations >= 3


def test_every_song_needs_a_human_video(library, flow_client, tmp_path):
    with pytest.raises(ValueError, match="mPO1"):
        make_wrapper(library, flow_client, write_store(tmp_path, {"mBR0": 40}))


def test_raw_music_policy_acts_as_the_wrapped_policy_on_m_t(library, flow_client, tmp_path):
    store = write_store(tmp_path)
    # Continuous actions (Pendulum's torque) make the comparison exact: a wrong music row changes them.
    model = PPO("MlpPolicy", make_wrapper(library, flow_client, store, env_id="Pendulum-v1"), n_steps=16, batch_size=16, device="cpu", seed=0)
    features = store.music("mBR0").features
    adapter = RawMusicPolicy(model, features)
    state = np.array([[0.3, -0.1, 0.2]], dtype=np.float32)
    embedding = np.random.default_rng(2).normal(size=(1, 512)).astype(np.float32)
    actions = []
    for frame in range(4):
        action, _ = adapter.predict(np.concatenate([embedding, state], axis=1), deterministic=True)
        expected, _ = model.predict(np.concatenate([features[frame][None], state], axis=1), deterministic=True)
        np.testing.assert_array_equal(action, expected)
        actions.append(action)
    assert len({a.item() for a in actions}) == 4  # each frame's music moves the action
    replay, _ = adapter.predict(np.concatenate([embedding, state], axis=1), episode_start=np.array([True]), deterministic=True)
    np.testing.assert_array_equal(replay, actions[0])
    with pytest.raises(ValueError, match="35 music features"):
        RawMusicPolicy(model, features[:, :20])


def test_ppo_trains_on_it_as_clients_rl_train_would_wrap_it(library, flow_client, tmp_path):
    from stable_baselines3.common.vec_env import VecMonitor

    venv = VecMonitor(make_wrapper(library, flow_client, write_store(tmp_path, {"mBR0": 12, "mPO1": 12})))
    model = PPO("MlpPolicy", venv, n_steps=32, batch_size=32, n_epochs=1, device="cpu", seed=0)
    model.learn(64)
    # 12-frame human videos: every episode ends within 11 steps, and the monitor saw them end
    # (64 steps over 2 envs: 32 each, so at least 2 whole episodes per env).
    assert len(model.ep_info_buffer) >= 4
    assert all(info["l"] <= 11 for info in model.ep_info_buffer)
    assert all(info["r"] <= 0 for info in model.ep_info_buffer)  # -L1 + penalties never pays


def test_clients_rl_train_trains_the_w_o_rm_baseline(reward_url, flow_url, music_dir, tmp_path):
    from clients.rl import train
    from clients.rl.config import TrainConfig

    store = write_store(tmp_path / "store", {"mBR0": 40, "mPO1": 40})
    out = tmp_path / "run"
    args = ["cartpole", "--reward", "l1-flow", "--flow-url", flow_url, "--reward-url", reward_url, "--store", str(store.path),
            "--music", str(music_dir), "--out", str(out), "--n-envs", "2", "--vec-env", "dummy", "--frame-size", str(FRAME),
            "--ppo-n-steps", "64", "--batch-size", "64", "--ppo-n-epochs", "1", "--net-arch", "16,16",
            "--total-steps", "128", "--checkpoint-every", "128"]
    assert train.main(args) == 0
    model = PPO.load(out / "model.zip")
    assert model.observation_space.shape == (35 + 5,)  # [m_t ; s_t]: no reward-model music embedding
    assert TrainConfig.load(out / "config.yaml").reward == "l1-flow"

    # clients.rl.dance performs it on the raw music features it was trained on.
    from clients.rl import dance
    from clients.rl.media import media_streams

    danced = tmp_path / "dance"
    assert dance.main(["--policy", str(out / "model.zip"), "--audio", str(music_dir / "mBR0.wav"), "--out", str(danced),
                       "--reward-url", reward_url, "--video-size", "64"]) == 0
    assert media_streams(danced / "dance.mp4") == ["Video", "Audio"]
    assert json.loads((danced / "metrics.json").read_text())["frames"] == MUSIC_FRAMES


def test_l1_flow_training_needs_the_flow_service(reward_url, music_dir, tmp_path, capsys):
    from clients.rl import train

    assert train.main(["cartpole", "--reward", "l1-flow", "--reward-url", reward_url, "--music", str(music_dir),
                       "--out", str(tmp_path / "run")]) == 2
    assert "give --flow-url" in capsys.readouterr().err
