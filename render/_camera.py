"""Pinhole camera rays. Pixel (0, 0) is the top-left; the box filter averages samples
spread uniformly over each pixel's square."""

from __future__ import annotations

import jax.numpy as jnp

from ._geometry import normalize
from ._scene import Camera


def camera_frame(cam: Camera):
    forward = normalize(cam.look_at - cam.eye)
    right = normalize(jnp.cross(forward, cam.up))
    up = jnp.cross(right, forward)
    return forward, right, up


def camera_ray(cam: Camera, row, col, jx, jy):
    """Unit direction of the ray through image position (col + jx, row + jy) in pixels."""
    forward, right, up = camera_frame(cam)
    tan_half = jnp.tan(jnp.deg2rad(cam.fov) / 2)
    aspect = cam.width / cam.height
    x = (2 * (col + jx) / cam.width - 1) * tan_half * aspect
    y = (1 - 2 * (row + jy) / cam.height) * tan_half
    return normalize(forward + x * right + y * up)
