"""Frames of a MuJoCo scene drawn from its geoms' poses: each geom's convex hull projected through
the camera and filled with OpenCV, with sub-pixel precision and anti-aliasing, on a still textured
backdrop.

Why not MuJoCo's own renderer: with software EGL (llvmpipe, the only GL on a CPU machine) the
UR5e's visual meshes (390k vertices) cost 90-160 ms a frame even at 64x64, which leaves SAC two
env steps a second. The convex hulls of the collision geoms (a few thousand vertices in all) are
placed and projected with one product for all of them and drawn in about a millisecond. What the
reward model needs of a frame is where the moving parts are, drawn smoothly enough that a slow
motion makes a steady flow (see ``docs/internals.md``, "Agents' frames and the reward"); it does
not need shading.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from clients.rl.envs.frames import backdrop
from dance.data.synth_dancer import SUBPIXEL_SHIFT, subpixel_points

_CIRCLE_POINTS = 16
"""Points on each rim of a cylinder or capsule, and per great circle of a sphere."""


@dataclass(frozen=True)
class Part:
    """One drawn geom: its id, the convex hull of its shape in its own frame ``(K, 3)``, and its colour."""

    geom: int
    hull: np.ndarray
    colour: tuple[int, int, int]


def shape_points(model, geom: int) -> np.ndarray:
    """Points ``(K, 3)`` in the geom's frame whose convex hull is the geom's shape (meshes: the
    vertices of the hull of the mesh; boxes: corners; cylinders, capsules, spheres: rims)."""
    import mujoco
    from scipy.spatial import ConvexHull

    kind, size = model.geom_type[geom], model.geom_size[geom]
    if kind == mujoco.mjtGeom.mjGEOM_MESH:
        mesh = model.geom_dataid[geom]
        start, count = model.mesh_vertadr[mesh], model.mesh_vertnum[mesh]
        vertices = np.asarray(model.mesh_vert[start : start + count], dtype=np.float64)
        return vertices[ConvexHull(vertices).vertices]
    if kind == mujoco.mjtGeom.mjGEOM_BOX:
        signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=np.float64)
        return signs * size
    angles = np.linspace(0.0, 2 * math.pi, _CIRCLE_POINTS, endpoint=False)
    rim = np.stack([np.cos(angles), np.sin(angles), np.zeros_like(angles)], axis=1)
    if kind == mujoco.mjtGeom.mjGEOM_SPHERE:
        return np.concatenate([rim, rim[:, [0, 2, 1]], rim[:, [2, 0, 1]]]) * size[0]
    if kind in (mujoco.mjtGeom.mjGEOM_CYLINDER, mujoco.mjtGeom.mjGEOM_CAPSULE):
        # A capsule's hull is its cylinder plus the caps; two rims beyond each end approximate them.
        ends = [-size[1], size[1]]
        if kind == mujoco.mjtGeom.mjGEOM_CAPSULE:
            ends += [-size[1] - size[0], size[1] + size[0]]
        points = [rim * (size[0] if abs(z) <= size[1] else size[0] * 0.5) + (0.0, 0.0, z) for z in ends]
        return np.concatenate(points)
    raise ValueError(f"geom {geom}: type {int(kind)} cannot be drawn (mesh, box, sphere, cylinder and capsule can)")


class SilhouetteRenderer:
    """Draws ``parts`` as seen from a MuJoCo camera, farthest first, onto `backdrop`.

    ``render(data)`` returns ``(height, width, 3)`` uint8 RGB, upright. The projection is MuJoCo's
    pinhole camera (its ``cam_xpos``, ``cam_xmat`` and vertical ``fovy``), so a point lands on the
    same pixel as in MuJoCo's own rendering of the scene.
    """

    def __init__(self, model, parts: Sequence[Part], camera: int, height: int, width: int):
        if not parts:
            raise ValueError("nothing to draw: no parts")
        self.parts = list(parts)
        self.camera = camera
        self.height, self.width = height, width
        self.focal = (height / 2) / math.tan(math.radians(float(model.cam_fovy[camera])) / 2)
        self._geoms = np.array([p.geom for p in self.parts])
        # All hull points in one array, so one product per frame places every part.
        self._points = np.concatenate([p.hull for p in self.parts])
        self._owner = np.repeat(self._geoms, [len(p.hull) for p in self.parts])
        self._bounds = np.cumsum([0] + [len(p.hull) for p in self.parts])
        self._outline = max(1, round(width / 96))

    def project(self, data, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points ``(..., 3)`` -> pixel coordinates ``(..., 2)`` (x right, y down, pixel centres
        at integers + 0.5) and depth in metres in front of the camera ``(...)``."""
        rotation = np.asarray(data.cam_xmat[self.camera]).reshape(3, 3)
        in_camera = (np.asarray(points) - data.cam_xpos[self.camera]) @ rotation  # camera x right, y up, looking down -z
        depth = -in_camera[..., 2]
        safe = np.maximum(depth, 1e-6)
        pixels = np.stack(
            [self.width / 2 + self.focal * in_camera[..., 0] / safe, self.height / 2 - self.focal * in_camera[..., 1] / safe], axis=-1
        )
        return pixels, depth

    def render(self, data) -> np.ndarray:
        frame = backdrop(self.height, self.width).copy()
        _, centre_depth = self.project(data, data.geom_xpos[self._geoms])
        rotations = np.asarray(data.geom_xmat).reshape(-1, 3, 3)[self._owner]
        world = np.einsum("nij,nj->ni", rotations, self._points) + data.geom_xpos[self._owner]
        pixels = subpixel_points(self.project(data, world)[0])
        for index in np.argsort(-centre_depth):
            part = self.parts[index]
            if centre_depth[index] <= 0:
                continue  # behind the camera
            outline = cv2.convexHull(pixels[self._bounds[index] : self._bounds[index + 1]].reshape(-1, 1, 2))
            cv2.fillConvexPoly(frame, outline, part.colour, cv2.LINE_AA, SUBPIXEL_SHIFT)
            dark = tuple(int(c * 0.6) for c in part.colour)
            cv2.polylines(frame, [outline], True, dark, self._outline, cv2.LINE_AA, SUBPIXEL_SHIFT)
        return frame

    def close(self) -> None:
        """Nothing to free (no GL context); here so that either renderer can be closed alike."""
