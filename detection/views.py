"""Alg. 1, line 2: viewpoints on a Fibonacci sphere, and the pinhole cameras looking from
them at the unit sphere."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def fibonacci_sphere(n: int) -> np.ndarray:
    """`n` near-uniform unit directions (the golden-angle spiral)."""
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    phi = np.pi * (3.0 - np.sqrt(5.0)) * i
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


@dataclass(frozen=True)
class Camera:
    """A pinhole camera at `eye` looking at the origin with a square field of view."""

    eye: np.ndarray          # (3,)
    rotation: np.ndarray     # (3, 3) rows: right, up, back (camera axes in world frame)
    tan_half: float          # tan(fov / 2)
    near: float
    far: float
    size: int

    @classmethod
    def looking_at_origin(cls, direction, distance: float, size: int, margin: float = 1.05):
        d = np.asarray(direction, dtype=np.float64)
        d = d / np.linalg.norm(d)
        eye = d * distance
        back = d
        up0 = np.array([0.0, 1.0, 0.0]) if abs(d[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
        right = np.cross(up0, back)
        right /= np.linalg.norm(right)
        up = np.cross(back, right)
        half = np.arcsin(min(1.0, margin / distance))
        return cls(eye, np.stack([right, up, back]), float(np.tan(half)),
                   max(1e-3, distance - 1.5), distance + 1.5, size)

    def view_projection(self) -> np.ndarray:
        """The 4x4 world -> clip matrix (OpenGL conventions)."""
        view = np.eye(4)
        view[:3, :3] = self.rotation
        view[:3, 3] = -self.rotation @ self.eye
        n, f, t = self.near, self.far, self.tan_half
        proj = np.zeros((4, 4))
        proj[0, 0] = proj[1, 1] = 1.0 / t
        proj[2, 2] = -(f + n) / (f - n)
        proj[2, 3] = -2 * f * n / (f - n)
        proj[3, 2] = -1.0
        return proj @ view

    def pixel_rays(self, pixels: np.ndarray) -> np.ndarray:
        """Unit world directions through the centers of flat pixel indices, rows counted from
        the bottom as OpenGL reads a framebuffer."""
        pixels = np.asarray(pixels)
        row, col = np.divmod(pixels, self.size)
        x = (2.0 * (col + 0.5) / self.size - 1.0) * self.tan_half
        y = (2.0 * (row + 0.5) / self.size - 1.0) * self.tan_half
        cam = np.stack([x, y, -np.ones_like(x)], axis=1)
        world = cam @ self.rotation
        return world / np.linalg.norm(world, axis=1, keepdims=True)


def cameras(n_views: int, size: int, distance: float, margin: float) -> list[Camera]:
    return [Camera.looking_at_origin(d, distance, size, margin) for d in fibonacci_sphere(n_views)]
