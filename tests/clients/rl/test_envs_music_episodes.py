import pytest

import clients.rl.envs as envs


def test_episode_runs_on_one_track_from_a_random_start_until_the_step_limit():
    env = envs.make_dance_env("cartpole", tracks=[("song", 5000)], max_steps=50)
    _, info = env.reset(seed=0)
    start = info["music_frame"]
    assert info["track_id"] == "song" and 0 <= start <= 5000 - 1 - 50
    for step in range(1, 51):
        env.unwrapped._physics.state[:] = 0.0  # keep the cart home: only the music clock may end it
        _, _, terminated, truncated, info = env.step(step % 2)
        assert info["music_frame"] == start + step and info["track_id"] == "song"
        assert not terminated and truncated == (step == 50)


def test_episode_is_truncated_when_the_track_ends():
    env = envs.make_dance_env("cartpole", tracks=[("short", 30)])
    _, info = env.reset(seed=0, options={"track_id": "short", "start": 20})
    for frame in range(21, 30):
        env.unwrapped._physics.state[:] = 0.0
        _, _, _, truncated, info = env.step(0)
        assert info["music_frame"] == frame
        assert truncated == (frame == 29)  # the last music frame is the last step


def test_starts_and_tracks_are_drawn_at_random():
    env = envs.make_dance_env("cartpole", tracks=[("a", 2000), ("b", 2000)])
    draws = [env.reset(seed=seed)[1] for seed in range(40)]
    assert {d["track_id"] for d in draws} == {"a", "b"}
    assert len({d["music_frame"] for d in draws}) > 30
    assert all(0 <= d["music_frame"] <= 2000 - 1 - 1000 for d in draws)


def test_same_seed_gives_the_same_song_and_start():
    env = envs.make_dance_env("cartpole", tracks=[("a", 2000), ("b", 3000)])
    first = env.reset(seed=7)[1]
    second = env.reset(seed=7)[1]
    assert (first["track_id"], first["music_frame"]) == (second["track_id"], second["music_frame"])


def test_unknown_track_and_bad_start_are_refused():
    env = envs.make_dance_env("cartpole", tracks=[("a", 100)])
    with pytest.raises(ValueError, match="unknown track"):
        env.reset(options={"track_id": "nope"})
    with pytest.raises(ValueError, match="start"):
        env.reset(options={"track_id": "a", "start": 99})
