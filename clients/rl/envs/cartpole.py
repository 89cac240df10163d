"""CartPole that dances: gymnasium's cart-pole physics at 60 Hz, free to swing all the way round.

Paper §4.1: there is no pole-angle termination; leaving the camera view ends the episode with a
-1 penalty, and the reward-model similarity is scaled down the farther the cart is from the centre.
The frame is drawn with OpenCV inside `step` and handed over in ``info["frame"]``.
"""

from __future__ import annotations

import math
from typing import Any

import cv2
import gymnasium as gym
import numpy as np
from gymnasium.envs.classic_control.cartpole import CartPoleEnv
from numpy.typing import ArrayLike

from clients.rl.envs.frames import DEFAULT_FRAME_SIZE, backdrop
from dance.data.synth_dancer import SUBPIXEL_SHIFT, subpixel_points

FPS = 60
VIEW_HALF_WIDTH = 2.4
"""Metres from the centre to either edge of the camera view (gymnasium's own world width)."""

OUT_OF_VIEW_PENALTY = -1.0

START_POSES = ("hanging", "upright")
"""Where episodes start. Hanging (the default) is at rest: a pole dropped from upright swings all
the way round for ever (the physics has no friction), and PPO then learns to keep it spinning,
the easiest motion to earn similarity with, instead of stopping on the beats."""


def centre_factor(x: float, half_width: float = VIEW_HALF_WIDTH) -> float:
    """Reward scale for a cart at position ``x``: 1 at the centre, falling linearly to 0 at the edge."""
    return float(max(0.0, 1.0 - abs(x) / half_width))


class DancingCartPoleEnv(gym.Env):
    """Cart-pole with a free pole, 60 steps per second, rendered frames in ``info["frame"]``.

    Observation ``(5,)`` float32: cart position (m), cart velocity (m/s), cos and sin of the pole
    angle (0 = upright), pole angular velocity (rad/s). Action: Discrete(2), push left / right.

    Each step's info has ``frame`` ``(H, W, 3)`` uint8 RGB, ``penalty`` (-1 on the step the cart
    leaves the view, else 0), ``reward_scale`` (`centre_factor` of the cart position) and
    ``speed``: the summed speed of cart and pole tip in m/s (the kinematic speed of the dance).
    The env's own reward is the penalty; the reward-model part is added by the VecEnv wrapper.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": FPS}

    def __init__(self, frame_size: int | tuple[int, int] = DEFAULT_FRAME_SIZE, render_mode: str | None = None, start: str = "hanging"):
        if start not in START_POSES:
            raise ValueError(f"start must be one of {', '.join(START_POSES)}, got {start!r}")
        self.start = start
        self.frame_height, self.frame_width = (frame_size, frame_size) if isinstance(frame_size, int) else frame_size
        if self.frame_height < 16 or self.frame_width < 16:
            raise ValueError(f"frame_size must be at least 16 pixels, got {frame_size}")
        self.render_mode = render_mode
        self._physics = CartPoleEnv()
        self._physics.tau = 1.0 / FPS
        self._physics.x_threshold = VIEW_HALF_WIDTH
        self._physics.theta_threshold_radians = math.inf
        self.action_space = self._physics.action_space
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(5,), dtype=np.float32)
        self._frame: np.ndarray | None = None

    @property
    def pole_length(self) -> float:
        """Full length of the pole in metres (gymnasium stores half of it)."""
        return 2.0 * self._physics.length

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        """A random start near the ``start`` pose: each of position, velocity, angle from the pose and
        angular velocity uniform in +-0.05 (gymnasium's start noise). ``options={"pole": "down"}``
        starts exactly at rest at the centre with the pole hanging straight down instead."""
        super().reset(seed=seed)
        # The physics draws its initial state from its own generator: seed it from ours.
        self._physics.reset(seed=int(self.np_random.integers(2**31)))
        if self.start == "hanging":
            self._physics.state = self._physics.state + np.array([0.0, 0.0, math.pi, 0.0])
        if (options or {}).get("pole") == "down":
            self._physics.state = np.array([0.0, 0.0, math.pi, 0.0])
        return self._observation(), self._info(penalty=0.0)

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        _, _, left_view, _, _ = self._physics.step(action)
        penalty = OUT_OF_VIEW_PENALTY if left_view else 0.0
        return self._observation(), penalty, bool(left_view), False, self._info(penalty)

    def render(self) -> np.ndarray:
        """The last frame drawn, ``(H, W, 3)`` uint8 RGB."""
        if self._frame is None:
            raise RuntimeError("call reset() before render()")
        return self._frame

    def _observation(self) -> np.ndarray:
        x, x_dot, theta, theta_dot = self._physics.state
        return np.array([x, x_dot, math.cos(theta), math.sin(theta), theta_dot], dtype=np.float32)

    def _info(self, penalty: float) -> dict[str, Any]:
        x, x_dot, theta, theta_dot = (float(v) for v in self._physics.state)
        self._frame = draw_cartpole(x, theta, self.pole_length, self.frame_height, self.frame_width)
        return {
            "frame": self._frame,
            "penalty": penalty,
            "reward_scale": centre_factor(x),
            "speed": float(cartpole_speed(x_dot, theta, theta_dot, self.pole_length)),
        }


def cartpole_speed(x_dot: ArrayLike, theta: ArrayLike, theta_dot: ArrayLike, pole_length: float) -> np.ndarray:
    """Kinematic speed of the dance (m/s): the cart's speed plus the pole tip's, elementwise."""
    x_dot, theta, theta_dot = (np.asarray(v, dtype=np.float64) for v in (x_dot, theta, theta_dot))
    tip_vx = x_dot + pole_length * theta_dot * np.cos(theta)
    tip_vy = -pole_length * theta_dot * np.sin(theta)
    return np.abs(x_dot) + np.hypot(tip_vx, tip_vy)


def draw_cartpole(x: float, theta: float, pole_length: float, height: int, width: int) -> np.ndarray:
    """Draw the cart at ``x`` metres with the pole at ``theta`` rad (0 up, clockwise positive).

    The view spans ``2 * VIEW_HALF_WIDTH`` metres across; the rail sits at mid height so a pole
    hanging down or pointing up stays fully in the frame. Returns ``(height, width, 3)`` uint8 RGB.
    """
    frame = backdrop(height, width).copy()
    px_per_m = width / (2 * VIEW_HALF_WIDTH)
    rail_y = height / 2
    cart_x = width / 2 + x * px_per_m
    cart_w, cart_h = max(4.0, 0.5 * px_per_m), max(3.0, 0.3 * px_per_m)
    thickness = max(1, round(width / 64))
    cv2.line(frame, (0, round(rail_y)), (width - 1, round(rail_y)), (0, 0, 0), 1)
    # Sub-pixel, anti-aliased drawing: at 64 px a push moves the cart ~0.1 px a frame. Drawn on
    # whole pixels it would sit still and then jump a pixel, and its optical flow would be zero on
    # most frames and a spike on the rest, whatever the motion's timing.
    corners = np.array([[-cart_w, -cart_h], [cart_w, -cart_h], [cart_w, cart_h], [-cart_w, cart_h]]) / 2
    cv2.fillConvexPoly(frame, subpixel_points(corners + (cart_x, rail_y)), (40, 40, 40), cv2.LINE_AA, SUBPIXEL_SHIFT)
    tip = (cart_x + pole_length * px_per_m * math.sin(theta), rail_y - pole_length * px_per_m * math.cos(theta))
    pivot = tuple(subpixel_points([cart_x, rail_y]).tolist())
    cv2.line(frame, pivot, tuple(subpixel_points(tip).tolist()), (202, 152, 101), thickness + 1, cv2.LINE_AA, SUBPIXEL_SHIFT)
    cv2.circle(frame, pivot, max(1, thickness) << SUBPIXEL_SHIFT, (129, 132, 203), -1, cv2.LINE_AA, SUBPIXEL_SHIFT)
    return frame
