import math

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import clients.rl.envs as envs
from clients.rl.envs.cartpole import VIEW_HALF_WIDTH, DancingCartPoleEnv, centre_factor, draw_cartpole
from clients.rl.envs.frames import backdrop
from dance.flow import get_backend

POLE_BLUE = np.array([202, 152, 101])


def test_check_env_passes_on_the_registered_env():
    env = gym.make(envs.CARTPOLE_ID)
    check_env(env.unwrapped)
    assert env.spec.max_episode_steps == 1000


def test_steps_at_60_hz():
    env = DancingCartPoleEnv()
    env.reset(seed=0)
    env._physics.state = np.array([0.0, 1.0, 0.0, 0.0])
    obs, *_ = env.step(1)
    # Euler step of gymnasium's physics: x moves by tau * x_dot = 1/60 m before velocity updates.
    assert obs[0] == np.float32(1.0 / 60)


def test_pole_swings_through_a_full_turn_without_terminating():
    env = DancingCartPoleEnv()
    env.reset(seed=0)
    env._physics.state = np.array([0.0, 0.0, 0.0, 15.0])  # spin the pole: ~15 rad/s clears the top
    turned, previous = 0.0, 0.0
    for step in range(180):
        obs, reward, terminated, truncated, info = env.step(step % 2)  # left/right keeps the cart home
        angle = math.atan2(obs[3], obs[2])
        turned += (angle - previous + math.pi) % (2 * math.pi) - math.pi
        previous = angle
        assert not terminated and not truncated and reward == 0.0
    assert abs(turned) > 2 * math.pi


def test_leaving_the_view_ends_the_episode_with_minus_one():
    env = DancingCartPoleEnv()
    obs, _ = env.reset(seed=3)
    rewards = []
    for _ in range(600):
        obs, reward, terminated, truncated, info = env.step(1)
        rewards.append(reward)
        if terminated:
            break
    assert terminated and not truncated
    assert obs[0] > VIEW_HALF_WIDTH
    assert rewards[-1] == -1.0 and info["penalty"] == -1.0 and set(rewards[:-1]) == {0.0}
    assert info["frame"].shape == (64, 64, 3)  # the terminal frame is still delivered
    assert info["reward_scale"] == 0.0


def test_reward_scale_falls_with_distance_from_centre():
    assert centre_factor(0.0) == 1.0
    assert centre_factor(1.2) == 0.5
    assert centre_factor(-1.8) == 0.25
    assert centre_factor(3.0) == 0.0


def test_speed_is_cart_plus_pole_tip_speed():
    env = DancingCartPoleEnv()
    env.reset(seed=0)
    # Cart at 1 m/s, pole rigidly upright: cart and tip both move at 1 m/s.
    env._physics.state = np.array([0.0, 1.0, 0.0, 0.0])
    assert env._info(0.0)["speed"] == 2.0
    # Cart still, pole spinning at 2 rad/s: tip speed = 2 rad/s * 1 m pole.
    env._physics.state = np.array([0.0, 0.0, 0.7, 2.0])
    assert math.isclose(env._info(0.0)["speed"], 2.0)


def test_frames_show_the_pole_up_down_and_sideways():
    size = 96
    centre = size // 2
    up = draw_cartpole(0.0, 0.0, 1.0, size, size)
    down = draw_cartpole(0.0, math.pi, 1.0, size, size)
    right = draw_cartpole(0.0, math.pi / 2, 1.0, size, size)
    # The pole is 1 m = 10 px at 96 px for 4.8 m; look 7 px from the pivot.
    assert (up[centre - 7, centre] == POLE_BLUE).all() and not (up[centre + 7, centre] == POLE_BLUE).all()
    assert (down[centre + 7, centre] == POLE_BLUE).all() and not (down[centre - 7, centre] == POLE_BLUE).all()
    assert (right[centre, centre + 7] == POLE_BLUE).all()
    moved = draw_cartpole(1.2, 0.0, 1.0, size, size)  # 1.2 m right = a quarter of the view
    assert (moved[centre - 7, centre + size // 4] == POLE_BLUE).all()


def test_frame_size_is_configurable():
    env = envs.make_dance_env("cartpole", frame_size=(48, 80))
    _, info = env.reset(seed=0)
    assert info["frame"].shape == (48, 80, 3) and info["frame"].dtype == np.uint8


def test_reset_can_start_with_the_pole_hanging_at_rest():
    env = DancingCartPoleEnv(frame_size=32)
    state, info = env.reset(seed=3, options={"pole": "down"})
    np.testing.assert_allclose(state, [0.0, 0.0, -1.0, 0.0, 0.0], atol=1e-6)  # cos(pi) = -1
    assert info["speed"] == 0.0


def test_a_sub_pixel_move_shows_in_the_frame():
    # 1 cm is 0.13 px at 64 px for 4.8 m: drawn on whole pixels the frame would not change.
    still = draw_cartpole(0.0, math.pi, 1.0, 64, 64)
    assert (draw_cartpole(0.01, math.pi, 1.0, 64, 64) != still).any()
    assert (draw_cartpole(0.0, math.pi + 0.01, 1.0, 64, 64) != still).any()


def test_the_flow_of_a_moving_cart_stays_on_the_cart():
    # 10 cm right is 1.33 px at 64 px. On a flat white frame DIS spread it over a quarter of the
    # pixels more than 20 px from the cart; the textured backdrop keeps them still.
    flow = get_backend("dis").estimate(draw_cartpole(0.0, math.pi, 1.0, 64, 64)[None], draw_cartpole(0.1, math.pi, 1.0, 64, 64)[None])[0]
    yy, xx = np.mgrid[0:64, 0:64]
    far = np.hypot(yy - 32, xx - 32) > 20
    assert (np.linalg.norm(flow, axis=0)[far] > 0.1).mean() < 0.05
    assert 0.3 < flow[0, 29:35, 29:36].mean() < 2.0  # the cart itself moves right


def test_the_backdrop_is_still_and_shared():
    assert backdrop(48, 64) is backdrop(48, 64) and not backdrop(48, 64).flags.writeable
    env = DancingCartPoleEnv(frame_size=64)
    _, first = env.reset(seed=0)
    _, _, _, _, second = env.step(1)
    corner = (slice(0, 8), slice(0, 8))  # far from the cart and the rail
    np.testing.assert_array_equal(first["frame"][corner], second["frame"][corner])


def test_episodes_start_near_hanging_at_rest_or_upright_when_asked():
    hanging = DancingCartPoleEnv(frame_size=32)
    for seed in range(5):
        x, x_dot, cos, sin, omega = hanging.reset(seed=seed)[0]
        assert cos < -0.99 and max(abs(x), abs(x_dot), abs(omega)) <= 0.05  # within gymnasium's +-0.05
    upright = DancingCartPoleEnv(frame_size=32, start="upright")
    assert upright.reset(seed=0)[0][2] > 0.99
    with pytest.raises(ValueError, match="hanging, upright"):
        DancingCartPoleEnv(start="sideways")
