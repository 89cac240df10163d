import subprocess
import sys

import numpy as np
import pytest

pytestmark = pytest.mark.robosuite


@pytest.fixture(scope="module")
def env():
    import gymnasium as gym

    import clients.rl.envs as envs

    env = gym.make(envs.UR5E_ID).unwrapped
    yield env
    env.close()


def _grip_site_height_above_base(env) -> float:
    sim = env._stage.sim
    grip = sim.data.site_xpos[sim.model.site_name2id("gripper0_right_grip_site")][2]
    base = sim.data.body_xpos[sim.model.body_name2id("robot0_base")][2]
    return float(grip - base)


def test_check_env_passes(env):
    from gymnasium.utils.env_checker import check_env

    check_env(env, skip_render_check=True)


def test_seven_dof_joint_position_control_with_clipped_torques(env):
    from clients.rl.envs.ur5e import TORQUE_FRACTION

    env.reset(seed=0)
    assert env.action_space.shape == (7,)
    arm = env._robot.composite_controller.part_controllers["right"]
    assert type(arm).__name__ == "JointPositionController"
    # UR5e actuators: 150 N m for the big joints, 28 N m for the wrist (robosuite's ur5e xml).
    np.testing.assert_allclose(arm.actuator_max, TORQUE_FRACTION * np.array([150, 150, 150, 28, 28, 28]))
    np.testing.assert_allclose(arm.actuator_min, -arm.actuator_max)


def test_initial_joints_are_random_and_seeded(env):
    first = env.reset(seed=1)[0]
    again = env.reset(seed=1)[0]
    other = env.reset(seed=2)[0]
    np.testing.assert_array_equal(first, again)
    assert np.abs(first[:12] - other[:12]).max() > 0.05


def test_recovery_starts_put_a_link_below_the_base():
    import gymnasium as gym

    import clients.rl.envs as envs

    recovering = gym.make(envs.UR5E_ID, recovery_starts=1.0).unwrapped
    heights = []
    try:
        for seed in range(12):
            recovering.reset(seed=seed)
            heights.append(recovering.lowest_link_height())
            assert recovering.lowest_link_height() == pytest.approx(_lowest_body_height(recovering), abs=1e-9)
    finally:
        recovering.close()
    # The drawn pose lies 2-70 cm below the base; reset's +-0.5 rad noise lifts a few out again.
    assert sum(h < 0 for h in heights) >= 6 and min(heights) > -0.91  # never through the floor
    with pytest.raises(ValueError, match="recovery_starts is a fraction"):
        gym.make(envs.UR5E_ID, recovery_starts=1.5)


def test_standing_starts_have_every_link_above_the_base(env):
    for seed in range(12):
        env.reset(seed=seed)
        assert _lowest_body_height(env) > 0.05


def _lowest_body_height(env) -> float:
    # Every arm and gripper body but the base's own, from MuJoCo's body table by name.
    sim = env._stage.sim
    names = [sim.model.body_id2name(i) for i in range(sim.model.nbody)]
    ids = [i for i, n in enumerate(names) if n and (n.startswith("robot0_") or n.startswith("gripper0_")) and "base" not in n]
    base = sim.data.body_xpos[sim.model.body_name2id("robot0_base")][2]
    return float(sim.data.body_xpos[ids, 2].min() - base)


def test_arm_below_its_base_gives_minus_one(env):
    env.reset(seed=0)
    env._robot.set_robot_joint_positions(np.array([0.0, 0.0, 1.57, 0.0, 0.0, 0.0]))  # forearm hangs down
    _, reward, terminated, truncated, info = env.step(np.zeros(7))
    assert _grip_site_height_above_base(env) < -0.1
    assert reward == -1.0 and info["penalty"] == -1.0 and not terminated and not truncated

    env._robot.set_robot_joint_positions(np.array([0.0, -1.57, 0.0, 0.0, 0.0, 0.0]))  # arm straight up
    _, reward, _, _, info = env.step(np.zeros(7))
    assert _grip_site_height_above_base(env) > 0.5
    assert reward == 0.0 and info["penalty"] == 0.0


def test_frames_are_upright_and_speed_is_the_joint_velocity_norm(env):
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.ones(7, dtype=np.float32))
    frame = info["frame"]
    assert frame.shape == (64, 64, 3) and frame.dtype == np.uint8
    # Upright: the top rows are the grey wall above the arm's reach (z > 1.95 m), the bottom
    # middle is the black pedestal the arm stands on; upside down it would be the other way round.
    wall, pedestal = frame[0:6, 26:38].mean(), frame[50:60, 28:36].mean()
    assert wall > pedestal + 40
    assert info["speed"] == pytest.approx(float(np.linalg.norm(env._robot._joint_velocities)))
    assert info["speed"] > 0


def test_triton_still_loads_after_the_renderer():
    # Regression: SB3 building its optimizers imports triton through torch; loaded after MuJoCo's
    # software-EGL context, it crashed the process (SIGSEGV).
    pytest.importorskip("triton")
    code = (
        "import clients.rl.envs as envs; envs.make_dance_env('InvertedPendulum-v5').reset(seed=0); "
        "e = envs.make_dance_env('ur5'); e.reset(seed=0); import torch._dynamo; print('ok')"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0 and result.stdout.strip().endswith("ok"), result.stderr[-2000:]
