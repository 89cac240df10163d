"""UR5e with a gripper that dances, simulated by robosuite in an empty arena at 60 Hz.

Paper §4.1 and its supplement: 7 DoF (6 arm joints + gripper), robosuite's joint-position
controller with the joint torques clipped to 90 % of the actuator range ("between -0.9 and 0.9"
of the maximum 1.0), random initial joints, -1 on every step where any link of the arm or
gripper is lower than the arm's base. As docs/internals.md (pitfalls) says: the light EmptyArena scene, offscreen
images drawn upright, and robosuite's own horizon disabled (``ignore_done``) so that time
limits are gymnasium truncations.

Frames are drawn from the arm's geom poses by default (`SilhouetteRenderer`: the convex hulls of
its collision geoms, projected through the camera, in well under a millisecond); ``renderer="mujoco"``
renders robosuite's visual meshes with MuJoCo instead, photoreal but ~100 ms a frame in software
EGL. Both look through the same camera.
"""

from __future__ import annotations

import logging
import os
from typing import Any

import gymnasium as gym
import numpy as np

from clients.rl.envs.frames import DEFAULT_FRAME_SIZE
from clients.rl.envs.silhouettes import Part, SilhouetteRenderer, shape_points

FPS = 60
TORQUE_FRACTION = 0.9
BELOW_BASE_PENALTY = -1.0
REST_POSE = (0.0, -1.57, 1.2, -1.2, -1.57, 0.0)
"""The arm standing up (radians, base to wrist), the pose `reset` adds noise to. robosuite's
default hangs the gripper at the height of a table top, which in the empty arena is the height of
the base: a quarter of its noisy starts began below the base, in the penalty, before the policy
acted. From this pose the lowest link starts at least 9 cm above the base (200 seeds)."""
INITIAL_JOINT_NOISE = 0.5
"""Half-width in radians of the uniform noise added to `REST_POSE` on reset."""
RECOVERY_POSE_SPREAD = (np.pi, 1.6, 1.6, 1.2, 1.2, 0.5)
"""Half-widths in radians, around `REST_POSE`, of the joints a recovery start is drawn from: every
base turn, the upper arm from behind the vertical to below the level, the elbow from straight to
folded. About one draw in six puts a link below the base."""
RECOVERY_DEPTH = (0.02, 0.7)
"""How far below the base (metres) the lowest link of a recovery start lies: clearly in the
penalty, and above the floor the base stands 0.91 m over."""
CAMERA = "dance_front"
CAMERA_POSE = ((0.85, 0.0, 1.35), (0.5, 0.5, 0.5, 0.5))
"""Level view along -x from 1.45 m in front of the base, 1.2 m of the scene high: the base sits near
the bottom edge and the space above it, where the arm dances without penalty, fills the frame, as
the dancers of the corpus fill theirs. An arm stretched out sideways leaves it, as a dancer's
arm can."""
RENDERERS = ("silhouettes", "mujoco")
ARM_COLOUR = (96, 128, 176)
"""Steel blue: the arm links stand out from the light grey backdrop in brightness as well as hue."""
GRIPPER_COLOUR = (52, 52, 58)
MOUNT_COLOUR = (40, 40, 40)
STATE_KEYS = ("robot0_joint_pos_cos", "robot0_joint_pos_sin", "robot0_joint_vel", "robot0_eef_pos", "robot0_gripper_qpos")
"""Proprioceptive observation s_t: 6 + 6 + 6 + 3 + 6 = 27 values."""


def _make_stage(**kwargs: Any):
    """Build robosuite's UR5e in an empty arena; robosuite is imported here because it is slow to import."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    logging.getLogger("robosuite_logs").setLevel(logging.ERROR)
    from robosuite.controllers import load_part_controller_config
    from robosuite.environments.manipulation.manipulation_env import ManipulationEnv
    from robosuite.models.arenas import EmptyArena
    from robosuite.models.tasks import ManipulationTask

    class DanceStage(ManipulationEnv):
        """A robot and nothing else: no table, no objects, no task reward."""

        def reward(self, action=None) -> float:
            return 0.0

        def _load_model(self) -> None:
            super()._load_model()
            robot_model = self.robots[0].robot_model
            robot_model.set_base_xpos(robot_model.base_xpos_offset["empty"])
            arena = EmptyArena()
            arena.set_origin([0, 0, 0])
            arena.set_camera(CAMERA, *CAMERA_POSE)
            self.model = ManipulationTask(mujoco_arena=arena, mujoco_robots=[robot_model])

    arm = dict(load_part_controller_config(default_controller="JOINT_POSITION"), gripper={"type": "GRIP"})
    controller = {"type": "BASIC", "body_parts": {"right": arm}}
    return DanceStage(robots="UR5e", controller_configs=controller, **kwargs)


class DancingUR5eEnv(gym.Env):
    """UR5e + Robotiq gripper, joint-position control at 60 Hz, frames in ``info["frame"]``.

    Action ``(7,)`` in [-1, 1]: six joint-position deltas and the gripper. Observation ``(27,)``
    float32 (`STATE_KEYS`). Info: ``frame`` ``(H, W, 3)`` uint8 RGB from the fixed front camera,
    ``penalty`` (-1 while any link is below the base), ``reward_scale`` 1, ``speed`` (norm of the
    six arm joint velocities, rad/s) and ``joint_velocities`` ``(6,)``. Never terminates by itself.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": FPS}

    def __init__(
        self,
        frame_size: int | tuple[int, int] = DEFAULT_FRAME_SIZE,
        render_mode: str | None = None,
        renderer: str = "silhouettes",
        recovery_starts: float = 0.0,
    ):
        if renderer not in RENDERERS:
            raise ValueError(f"renderer must be one of {', '.join(RENDERERS)}, got {renderer!r}")
        if not 0.0 <= recovery_starts <= 1.0:
            raise ValueError(f"recovery_starts is a fraction of resets, in [0, 1], got {recovery_starts}")
        self.recovery_starts = recovery_starts
        self.renderer = renderer
        self.frame_height, self.frame_width = (frame_size, frame_size) if isinstance(frame_size, int) else frame_size
        self.render_mode = render_mode
        self._stage = _make_stage(
            has_renderer=False,
            # Frames come from our own renderers (`_make_silhouettes`, `_make_renderer`), so robosuite needs none.
            has_offscreen_renderer=False,
            use_camera_obs=False,
            control_freq=FPS,
            horizon=10**9,
            ignore_done=True,
            hard_reset=False,
            initialization_noise={"type": "uniform", "magnitude": INITIAL_JOINT_NOISE},
        )
        self._robot = self._stage.robots[0]
        self._robot.init_qpos = np.array(REST_POSE)
        self._renderer = self._make_renderer() if renderer == "mujoco" else self._make_silhouettes()
        low, high = self._stage.action_spec
        self.action_space = gym.spaces.Box(low.astype(np.float32), high.astype(np.float32), dtype=np.float32)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(27,), dtype=np.float32)
        model = self._stage.sim.model
        self._base_body = model.body_name2id(self._robot.robot_model.root_body)
        # The base and its fixed base link sit at base height by construction: check the others.
        below_check = [b for b in self._robot.robot_model.bodies if "base" not in b]
        below_check += list(self._robot.gripper["right"].bodies)
        self._link_bodies = np.array([model.body_name2id(b) for b in below_check])
        self._frame: np.ndarray | None = None

    def _make_silhouettes(self) -> SilhouetteRenderer:
        # Group 0 holds robosuite's collision geoms: convex, low-poly, and the shape the physics uses.
        model = self._stage.sim.model._model
        robot = self._robot.robot_model
        colours = {robot.naming_prefix: ARM_COLOUR, self._robot.gripper["right"].naming_prefix: GRIPPER_COLOUR,
                   robot.base.naming_prefix: MOUNT_COLOUR}
        parts = []
        for geom in range(model.ngeom):
            name = self._stage.sim.model.geom_id2name(geom) or ""
            prefix = next((p for p in colours if name.startswith(p)), None)
            if model.geom_group[geom] == 0 and prefix is not None:
                parts.append(Part(geom, shape_points(model, geom), colours[prefix]))
        camera = self._stage.sim.model.camera_name2id(CAMERA)
        return SilhouetteRenderer(model, parts, camera, self.frame_height, self.frame_width)

    def _make_renderer(self):
        import mujoco

        # Software EGL spends most of a small frame on the 4096² shadow map and multisampling,
        # which are sized when a rendering context is made: turn them off before making ours.
        model = self._stage.sim.model._model
        model.vis.quality.shadowsize = 0
        model.vis.quality.offsamples = 0
        model.light_castshadow[:] = 0
        # Group 0 holds robosuite's collision meshes; show only the visual ones, as robosuite does.
        self._scene_option = mujoco.MjvOption()
        self._scene_option.geomgroup[0] = 0
        return mujoco.Renderer(model, self.frame_height, self.frame_width)

    def _clip_torques(self) -> None:
        # robosuite rebuilds its controllers on every reset, so the clip is applied after each one.
        arm = self._robot.composite_controller.part_controllers["right"]
        low, high = self._robot.torque_limits
        arm.actuator_min, arm.actuator_max = TORQUE_FRACTION * low, TORQUE_FRACTION * high

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        self._stage.rng = self.np_random
        recovery = self.recovery_starts > 0 and self.np_random.random() < self.recovery_starts
        self._robot.init_qpos = self._recovery_pose() if recovery else np.array(REST_POSE)
        observation = self._stage.reset()
        self._clip_torques()
        return self._state(observation), self._info()

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        action = np.clip(np.asarray(action, dtype=np.float64), self.action_space.low, self.action_space.high)
        observation, _, _, _ = self._stage.step(action)
        info = self._info()
        return self._state(observation), info["penalty"], False, False, info

    def render(self) -> np.ndarray:
        """The last frame drawn, ``(H, W, 3)`` uint8 RGB."""
        if self._frame is None:
            raise RuntimeError("call reset() before render()")
        return self._frame

    def close(self) -> None:
        self._renderer.close()
        self._stage.close()

    @property
    def rest_pose(self) -> np.ndarray:
        """`REST_POSE` ``(6,)`` in radians, which `reset` adds noise to."""
        return np.array(REST_POSE, dtype=np.float64)

    def _recovery_pose(self) -> np.ndarray:
        """Joint positions ``(6,)`` with the lowest link `RECOVERY_DEPTH` below the base. The
        policy only learns to climb back out of the penalty from states it has been in, and from
        `REST_POSE` it rarely gets there until it is deep in one: a dance that sank 49 cm below the
        base stayed there for half its steps. `reset` then adds its noise, which may lift a start
        out of the penalty again."""
        shallow, deep = RECOVERY_DEPTH
        for _ in range(1000):
            pose = np.array(REST_POSE) + self.np_random.uniform(-1.0, 1.0, 6) * RECOVERY_POSE_SPREAD
            self._robot.set_robot_joint_positions(pose)
            if -deep < self.lowest_link_height() < -shallow:
                return pose
        raise RuntimeError("no recovery start found in 1000 draws; RECOVERY_POSE_SPREAD no longer reaches below the base")

    def draw_pose(self, joint_positions: np.ndarray) -> np.ndarray:
        """The frame ``(H, W, 3)`` uint8 of the arm posed at ``joint_positions`` ``(6,)`` (radians),
        without physics: for scripted dances. The next `reset` restores a simulated state."""
        self._robot.set_robot_joint_positions(np.asarray(joint_positions, dtype=np.float64))
        return self._draw()

    def lowest_link_height(self) -> float:
        """Height in metres of the lowest arm/gripper link above the base (negative: below it)."""
        z = self._stage.sim.data.body_xpos[:, 2]
        return float(z[self._link_bodies].min() - z[self._base_body])

    def _state(self, observation: dict[str, np.ndarray]) -> np.ndarray:
        return np.concatenate([observation[key] for key in STATE_KEYS]).astype(np.float32)

    def _draw(self) -> np.ndarray:
        data = self._stage.sim.data._data
        if self.renderer == "silhouettes":
            return self._renderer.render(data)
        # mujoco.Renderer already flips OpenGL's bottom-up rows (robosuite's sim.render does not).
        self._renderer.update_scene(data, camera=CAMERA, scene_option=self._scene_option)
        return self._renderer.render().copy()

    def _info(self) -> dict[str, Any]:
        self._frame = self._draw()
        joint_velocities = np.array(self._robot._joint_velocities, dtype=np.float32)
        return {
            "frame": self._frame,
            "penalty": BELOW_BASE_PENALTY if self.lowest_link_height() < 0 else 0.0,
            "reward_scale": 1.0,
            "speed": float(np.linalg.norm(joint_velocities)),
            "joint_velocities": joint_velocities,
        }
