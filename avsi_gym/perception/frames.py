"""One validated RGBD capture, and the metric region-of-interest crop fed to a network.

A perception pipeline that runs on real camera arrays fails far from its input
when a depth image is in millimetres, an RGB image is float, or a pose is the
inverse or a reflection. :class:`RGBDFrame` checks all of that once, at the
boundary, with a message that names the argument and says what to do.

Pixel convention (shared with :mod:`avsi_gym.perception.deproject`): OpenCV's.
The pixel with integer index ``(u, v)`` (column, row) has its centre at image
coordinate ``(u, v)``; no ``+0.5`` is added anywhere, so ``K`` must put the
principal point in the same convention (``cx = (W - 1) / 2`` for a centred one).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from avsi_gym.perception.deproject import project

MILLIMETRE_DEPTH_MEDIAN = 20.0
"""A median valid depth above this many "metres" is a millimetre image: no
tabletop RGBD camera sees a surgical scene from 20 m."""
MAX_TRANSLATION_M = 20.0
"""A camera further than this from the world origin is a pose in millimetres."""
ROTATION_TOLERANCE = 1e-4
"""Rotations from calibration files are rounded (6 decimals, float32); within
this of orthonormal they are snapped to the nearest rotation, beyond it refused."""


@dataclass(frozen=True, eq=False)  # eq on arrays would be ambiguous
class RGBDFrame:
    """An RGB image, its registered metric depth, intrinsics and camera pose.

    ``depth`` is float32 metres along the optical axis, 0 where missing (NaN
    input becomes 0). ``K`` and ``T_world_cam`` follow the OpenCV pinhole
    convention (x right, y down, z forward). Construction validates everything
    and raises :class:`ValueError` naming the offending argument.
    """

    rgb: np.ndarray  # (H, W, 3) uint8
    depth: np.ndarray  # (H, W) float32, metres, 0 = missing
    K: np.ndarray  # (3, 3) float64, pixels
    T_world_cam: np.ndarray  # (4, 4) float64, rigid

    def __post_init__(self) -> None:
        rgb = _check_rgb(self.rgb)
        object.__setattr__(self, "rgb", rgb)
        object.__setattr__(self, "depth", _check_depth(self.depth, rgb.shape[:2]))
        object.__setattr__(self, "K", _check_K(self.K))
        object.__setattr__(self, "T_world_cam", _check_T(self.T_world_cam))

    @classmethod
    def from_arrays(cls, rgb: np.ndarray, depth: np.ndarray, K: np.ndarray, T_world_cam: np.ndarray) -> RGBDFrame:
        """Build a frame from whatever array-likes a camera driver returns."""
        return cls(rgb, depth, K, T_world_cam)

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W) in pixels."""
        return self.depth.shape  # type: ignore[return-value]

    @property
    def valid(self) -> np.ndarray:
        """(H, W) bool: pixels with a depth measurement."""
        return self.depth > 0


def _check_rgb(rgb: np.ndarray) -> np.ndarray:
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        hint = "; drop the alpha channel (rgb[..., :3])" if rgb.ndim == 3 and rgb.shape[2] == 4 else ""
        raise ValueError(f"rgb must be an (H, W, 3) array, got shape {rgb.shape}{hint}")
    if rgb.shape[0] == 0 or rgb.shape[1] == 0:
        raise ValueError(f"rgb is empty, shape {rgb.shape}")
    if rgb.dtype != np.uint8:
        if np.issubdtype(rgb.dtype, np.floating):
            hint = "convert it, e.g. (np.clip(rgb, 0, 1) * 255).round().astype(np.uint8) for a 0-1 image"
        else:
            hint = "convert it to uint8 (0-255)"
        raise ValueError(f"rgb must have dtype uint8, got {rgb.dtype}; {hint}")
    return np.ascontiguousarray(rgb)


def _check_depth(depth: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    depth = np.asarray(depth)
    if depth.ndim == 3 and depth.shape[2] == 1:
        depth = depth[..., 0]
    if depth.shape != hw:
        raise ValueError(f"depth must be (H, W) = {hw} to match rgb, got shape {depth.shape}")
    if not np.issubdtype(depth.dtype, np.floating):
        raise ValueError(
            f"depth must be floating-point metres, got dtype {depth.dtype} (raw sensor units?); "
            "convert it, e.g. depth.astype(np.float32) / 1000 for millimetres"
        )
    n_inf = int(np.isinf(depth).sum())
    if n_inf:
        raise ValueError(f"depth has {n_inf} infinite values; mark missing depth with 0 or NaN")
    depth = np.nan_to_num(depth.astype(np.float32), nan=0.0)
    n_neg = int((depth < 0).sum())
    if n_neg:
        raise ValueError(f"depth has {n_neg} negative values (min {depth.min():.4g}); depth must be >= 0 (0 = missing)")
    valid = depth[depth > 0]
    if valid.size and (median := float(np.median(valid))) > MILLIMETRE_DEPTH_MEDIAN:
        raise ValueError(f"depth looks like millimetres (median {median:.1f}); pass metres")
    return depth


def _check_K(K: np.ndarray) -> np.ndarray:
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"K must be a (3, 3) intrinsics matrix, got shape {K.shape}")
    if not np.isfinite(K).all():
        raise ValueError("K has non-finite entries")
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise ValueError(f"K focal lengths must be positive, got fx={K[0, 0]:.6g}, fy={K[1, 1]:.6g}")
    if K[1, 0] != 0 or not np.array_equal(K[2], [0.0, 0.0, 1.0]):
        raise ValueError(f"K must be upper triangular with last row [0, 0, 1], got\n{K}")
    return K


def _check_T(T: np.ndarray) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"T_world_cam must be a (4, 4) homogeneous transform, got shape {T.shape}")
    if not np.isfinite(T).all():
        raise ValueError("T_world_cam has non-finite entries")
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], rtol=0.0, atol=ROTATION_TOLERANCE):
        raise ValueError(f"T_world_cam last row must be [0, 0, 0, 1], got {T[3]}")
    R = T[:3, :3]
    err = float(np.abs(R.T @ R - np.eye(3)).max())
    if err > ROTATION_TOLERANCE:
        raise ValueError(
            f"T_world_cam rotation is not orthonormal (max |R^T R - I| = {err:.2e} > {ROTATION_TOLERANCE:g}); "
            "re-orthonormalise it (U @ Vt of its SVD) if it is a rounded rotation"
        )
    if np.linalg.det(R) < 0:
        raise ValueError("T_world_cam rotation has det -1 (a reflection: left-handed camera axes?)")
    if err > 1e-12:  # snap a rounded rotation; leave an exact one bit for bit
        U, _, Vt = np.linalg.svd(R)
        T = T.copy()
        T[:3, :3] = U @ Vt
    if (dist := float(np.linalg.norm(T[:3, 3]))) > MAX_TRANSLATION_M:
        raise ValueError(
            f"T_world_cam translation is {dist:.1f} m from the origin; it looks like millimetres, pass metres"
        )
    return T


def crop_to_roi(frame: RGBDFrame, p_world_centre: np.ndarray, size_m: float, out_px: int) -> RGBDFrame:
    """The square window of metric side ``size_m`` around a world point, resampled to ``out_px``.

    The window is ``size_m`` wide at the depth of ``p_world_centre``, so a
    network sees the rim at about the same scale whatever the camera's
    resolution (a 1920x1200 frame and the simulator's 320x200 give the same
    ROI). The window is cut at whole source pixels and ``K`` is adjusted
    exactly for the cut and the resampling; ``T_world_cam`` is unchanged. Parts
    outside the image are padded with rgb 0 and depth 0 (missing). Depth is
    resampled by nearest neighbour so that no depth is invented between two
    surfaces.
    """
    if not size_m > 0:
        raise ValueError(f"size_m must be positive, got {size_m}")
    if int(out_px) != out_px or out_px < 1:
        raise ValueError(f"out_px must be a positive integer, got {out_px}")
    p_world_centre = np.asarray(p_world_centre, dtype=np.float64)
    if p_world_centre.shape != (3,):
        raise ValueError(f"p_world_centre must be (3,), got shape {p_world_centre.shape}")
    uv, z = project(p_world_centre[None], frame.K, frame.T_world_cam)
    if not z[0] > 0:
        raise ValueError(f"p_world_centre is behind the camera (depth {z[0]:.4g} m)")
    K = frame.K
    n = np.maximum(np.rint(size_m * np.array([K[0, 0], K[1, 1]]) / z[0]), 1).astype(int)  # (w, h) source pixels
    x0, y0 = np.rint(uv[0] - (n - 1) / 2).astype(int)
    if _outside(frame.shape, x0, y0, n):
        raise ValueError("the ROI lies entirely outside the image")
    rgb, depth = _window(frame.rgb, x0, y0, n), _window(frame.depth, x0, y0, n)
    out = int(out_px)
    shrink = out < min(n)
    rgb = cv2.resize(rgb, (out, out), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
    # INTER_NEAREST_EXACT samples the source pixel under each output pixel's
    # centre, as the K below assumes; plain INTER_NEAREST is off by up to half a pixel.
    depth = cv2.resize(depth, (out, out), interpolation=cv2.INTER_NEAREST_EXACT)
    return RGBDFrame(rgb, depth, _crop_K(K, x0, y0, out / n), frame.T_world_cam)


def _window(img: np.ndarray, x0: int, y0: int, n: np.ndarray) -> np.ndarray:
    """``img[y0:y0+h, x0:x0+w]`` with zero padding where it leaves the image."""
    w, h = int(n[0]), int(n[1])
    out = np.zeros((h, w, *img.shape[2:]), dtype=img.dtype)
    H, W = img.shape[:2]
    xa, xb, ya, yb = max(x0, 0), min(x0 + w, W), max(y0, 0), min(y0 + h, H)
    if xa < xb and ya < yb:
        out[ya - y0 : yb - y0, xa - x0 : xb - x0] = img[ya:yb, xa:xb]
    return out


def _outside(hw: tuple[int, int], x0: int, y0: int, n: np.ndarray) -> bool:
    H, W = hw
    return x0 + n[0] <= 0 or y0 + n[1] <= 0 or x0 >= W or y0 >= H


def _crop_K(K: np.ndarray, x0: int, y0: int, scale: np.ndarray) -> np.ndarray:
    """Intrinsics after cutting at pixel ``(x0, y0)`` and resizing by ``scale`` (x, y).

    cv2.resize maps pixel centres: a source coordinate ``x`` (in the cut
    window) lands at ``(x + 0.5) * s - 0.5`` in the output.
    """
    sx, sy = scale
    A = np.array([[sx, 0.0, sx * (0.5 - x0) - 0.5], [0.0, sy, sy * (0.5 - y0) - 0.5], [0.0, 0.0, 1.0]])
    return A @ K


def rotate_view(frame: RGBDFrame, K_view: np.ndarray, R_world_view: np.ndarray, width: int, height: int) -> RGBDFrame:
    """``frame`` as a camera at the same optical centre, turned to ``R_world_view`` (OpenCV axes)
    with intrinsics ``K_view``, would see it: the envs' tool crops (``tool_cam``, ``jaw_cam``,
    turned toward the tools) cut from a dVRK's one frame.

    A view turned about the optical centre sees the same rays, so the warp is exact up to
    resampling: the homography ``K_frame R_frame_view K_view^-1`` maps each output pixel to
    the frame's, colour is sampled bilinearly, depth by nearest neighbour (no depth invented
    between two surfaces) and then measured along the new optical axis (a point's ``z``
    changes with the turn). Outside the frame: rgb 0, depth 0 (missing)."""
    width, height = int(width), int(height)
    if width < 1 or height < 1:
        raise ValueError(f"the view must have a positive size, got {width}x{height}")
    K_view = _check_K(K_view)
    T_world_view = np.eye(4)
    T_world_view[:3, :3], T_world_view[:3, 3] = R_world_view, frame.T_world_cam[:3, 3]
    T_world_view = _check_T(T_world_view)
    R_frame_view = frame.T_world_cam[:3, :3].T @ T_world_view[:3, :3]
    H_view_to_frame = frame.K @ R_frame_view @ np.linalg.inv(K_view)
    # WARP_INVERSE_MAP: the matrix maps output pixels to source pixels, as H does.
    rgb = cv2.warpPerspective(frame.rgb, H_view_to_frame, (width, height), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
    depth = cv2.warpPerspective(frame.depth, H_view_to_frame, (width, height), flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP)
    # A ray of the view with z_view = 1 has z_frame = s: a depth z_frame along it is z_frame / s in the view.
    u, v = np.meshgrid(np.arange(width, dtype=float), np.arange(height, dtype=float))
    rays_view = np.linalg.inv(K_view) @ np.stack([u.ravel(), v.ravel(), np.ones(u.size)])
    s = (R_frame_view[2] @ rays_view).reshape(height, width)
    depth = np.where(depth > 0, depth / np.maximum(s, 1e-9), 0.0).astype(np.float32)
    return RGBDFrame(rgb, depth, K_view, T_world_view)
