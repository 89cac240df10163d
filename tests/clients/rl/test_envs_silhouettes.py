"""The UR5e's drawn frames against MuJoCo's own rendering of the same geoms, and what the reward
model's flow backend sees of a small motion."""

import cv2
import numpy as np
import pytest

from dance.flow import get_backend

pytestmark = pytest.mark.robosuite

POSES = (
    np.zeros(6),
    np.array([0.6, -1.2, 1.4, -0.7, 1.2, 0.3]),
    np.array([-0.9, -1.9, 0.8, -1.8, -1.57, 2.0]),
)


@pytest.fixture(scope="module")
def env():
    from clients.rl.envs.ur5e import DancingUR5eEnv

    env = DancingUR5eEnv(frame_size=128, renderer="mujoco")
    env.reset(seed=0)
    yield env
    env.close()


def _mujoco_mask(env) -> np.ndarray:
    """Pixels that MuJoCo's renderer covers with the drawn geoms (its segmentation image)."""
    import mujoco

    from clients.rl.envs.ur5e import CAMERA

    silhouettes = env._make_silhouettes()
    option = mujoco.MjvOption()
    option.geomgroup[:] = 0
    option.geomgroup[0] = 1  # the collision geoms, the ones the silhouettes are made of
    renderer = env._renderer
    renderer.enable_segmentation_rendering()
    try:
        renderer.update_scene(env._stage.sim.data._data, camera=CAMERA, scene_option=option)
        segmentation = renderer.render()
    finally:
        renderer.disable_segmentation_rendering()
    ids, kinds = segmentation[..., 0], segmentation[..., 1]
    drawn = np.array([p.geom for p in silhouettes.parts])
    return (kinds == int(mujoco.mjtObj.mjOBJ_GEOM)) & np.isin(ids, drawn)


def _changed_from_backdrop(frame: np.ndarray) -> np.ndarray:
    """Pixels ``(H, W)`` bool where a drawn frame differs clearly from the bare backdrop."""
    from clients.rl.envs.frames import backdrop

    return np.abs(frame.astype(int) - backdrop(*frame.shape[:2])).sum(axis=2) > 30


def _drawn_mask(env) -> np.ndarray:
    return _changed_from_backdrop(env._make_silhouettes().render(env._stage.sim.data._data))


@pytest.mark.parametrize("pose", range(len(POSES)))
def test_silhouettes_cover_the_pixels_mujoco_renders(env, pose):
    # A second method: MuJoCo rasterises the same collision geoms through the same camera. The
    # hulls fill the concave bits of a mesh, and anti-aliased edges differ by a pixel, so the two
    # masks agree closely but not exactly.
    env._robot.set_robot_joint_positions(POSES[pose])
    mujoco_mask, drawn = _mujoco_mask(env), _drawn_mask(env)
    assert mujoco_mask.sum() > 500  # the arm and its mount fill a good part of the frame
    iou = (mujoco_mask & drawn).sum() / (mujoco_mask | drawn).sum()
    assert iou > 0.85, iou


def test_a_one_centimetre_move_of_the_gripper_shows(env):
    from clients.rl.envs.ur5e import DancingUR5eEnv

    small = DancingUR5eEnv(frame_size=64)
    try:
        small.reset(seed=0)
        pose = np.array(small._robot._joint_positions)
        sim = small._stage.sim
        site = sim.model.site_name2id("gripper0_right_grip_site")
        before_xyz = sim.data.site_xpos[site].copy()
        before = small.draw_pose(pose)
        # Turning the last wrist joint barely moves the grip site; the shoulder lift moves it by its
        # distance from the shoulder: find the angle that moves the gripper 1 cm.
        reach = np.linalg.norm(before_xyz - sim.data.body_xpos[sim.model.body_name2id("robot0_upper_arm_link")])
        moved_pose = pose + np.array([0.0, 0.01 / reach, 0, 0, 0, 0])
        after = small.draw_pose(moved_pose)
        assert np.linalg.norm(sim.data.site_xpos[site] - before_xyz) == pytest.approx(0.01, rel=0.2)
        changed = np.abs(after.astype(int) - before.astype(int)).sum(axis=2) > 0
        assert changed.sum() >= 3  # ~0.4 px at 64 px: sub-pixel drawing still changes the edge pixels
    finally:
        small.close()


def test_the_flow_of_a_moving_arm_stays_on_the_arm(env):
    from clients.rl.envs.ur5e import DancingUR5eEnv

    small = DancingUR5eEnv(frame_size=64)
    try:
        small.reset(seed=0)
        pose = np.array(small._robot._joint_positions)
        first = small.draw_pose(pose)
        # Shoulder lift: the standing arm leans, every link above the shoulder moves.
        second = small.draw_pose(pose + np.array([0.0, 0.05, 0.0, 0.0, 0.0, 0.0]))
        arm = _changed_from_backdrop(first) | _changed_from_backdrop(second)
        # DIS works on 8 px patches at 64 px: motion may bleed into the backdrop that far, not farther.
        near = cv2.dilate(arm.astype(np.uint8), np.ones((17, 17), np.uint8)) > 0
        assert (~near).sum() > 1000
        flow = get_backend("dis").estimate(first[None], second[None])[0]
        speed = np.linalg.norm(flow, axis=0)
        assert (speed[~near] > 0.1).mean() < 0.05  # the textured backdrop stays still
        moved = np.abs(second.astype(int) - first.astype(int)).sum(axis=2) > 30
        assert moved.sum() > 20 and speed[moved].mean() > 0.2  # and where the arm moved, the flow does too
    finally:
        small.close()


def test_drawn_frames_are_fast_enough_to_train_on():
    # Not a timing test: a regression guard that the default UR5e never builds MuJoCo's GL renderer.
    from clients.rl.envs.silhouettes import SilhouetteRenderer
    from clients.rl.envs.ur5e import DancingUR5eEnv

    default = DancingUR5eEnv(frame_size=32)
    try:
        assert isinstance(default._renderer, SilhouetteRenderer)
        _, info = default.reset(seed=0)
        assert info["frame"].shape == (32, 32, 3)
    finally:
        default.close()
    with pytest.raises(ValueError, match="silhouettes, mujoco"):
        DancingUR5eEnv(renderer="pov-ray")
