"""Pinhole projection and deprojection between pixels, camera and world frames.

Convention (OpenCV's): camera axes x right, y down, z forward; depth is metres
along the optical axis (``z`` of ``p_cam``, not the ray length). The pixel with
integer index ``(u, v)`` (column ``u``, row ``v``) has its centre at image
coordinate ``(u, v)``: **no +0.5 is added**, so :func:`deproject` of the pixel
that :func:`project` lands on at an integer ``(u, v)`` gives back the point
exactly. ``K`` must use the same convention (a calibrated OpenCV ``K`` does).

    p_cam   = z * K^-1 [u, v, 1]
    p_world = T_world_cam @ [p_cam, 1]
"""

from __future__ import annotations

import numpy as np


def world_to_cam(p_world: np.ndarray, T_world_cam: np.ndarray) -> np.ndarray:
    """(N, 3) world points in the camera frame."""
    R, t = T_world_cam[:3, :3], T_world_cam[:3, 3]
    return (np.asarray(p_world, dtype=np.float64) - t) @ R


def cam_to_world(p_cam: np.ndarray, T_world_cam: np.ndarray) -> np.ndarray:
    """(N, 3) camera-frame points in the world frame."""
    R, t = T_world_cam[:3, :3], T_world_cam[:3, 3]
    return np.asarray(p_cam, dtype=np.float64) @ R.T + t


def project(p_world: np.ndarray, K: np.ndarray, T_world_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates ``uv`` (N, 2) and depths ``z`` (N,) of world points.

    Points at or behind the camera (``z <= 0``) get ``uv = NaN``: they have no
    pixel, and a finite value there would look like one.
    """
    p_world = np.asarray(p_world, dtype=np.float64)
    if p_world.ndim != 2 or p_world.shape[1] != 3:
        raise ValueError(f"p_world must be (N, 3), got shape {p_world.shape}")
    p_cam = world_to_cam(p_world, T_world_cam)
    z = p_cam[:, 2]
    front = z > 0
    uvw = p_cam @ np.asarray(K, dtype=np.float64).T
    uv = np.full((len(p_cam), 2), np.nan)
    uv[front] = uvw[front, :2] / z[front, None]
    return uv, z


def deproject(mask: np.ndarray, depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Camera-frame points (N, 3) of the masked pixels that have a depth.

    Pixels with missing depth (0 or NaN) are skipped, so N is at most
    ``mask.sum()``. Points come in row-major pixel order.
    """
    mask, depth = np.asarray(mask), np.asarray(depth)
    if mask.shape != depth.shape or mask.ndim != 2:
        raise ValueError(f"mask {mask.shape} and depth {depth.shape} must be the same (H, W)")
    if mask.dtype != bool:
        raise ValueError(f"mask must be bool, got dtype {mask.dtype}")
    with np.errstate(invalid="ignore"):
        v, u = np.nonzero(mask & (depth > 0) & np.isfinite(depth))
    z = depth[v, u].astype(np.float64)
    uv1 = np.stack([u, v, np.ones_like(u)], axis=1).astype(np.float64)
    rays = np.linalg.solve(np.asarray(K, dtype=np.float64), uv1.T).T  # K^-1 [u, v, 1], z = 1
    return rays * z[:, None]
