"""Geometry of the rim perception pipeline: frames, (de)projection, RANSAC circle fit."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import avsi_gym  # noqa: F401  (registers the envs)
from avsi_gym.camera import VESSEL
from avsi_gym.perception.deproject import cam_to_world, deproject, project
from avsi_gym.perception.frames import RGBDFrame, crop_to_roi
from avsi_gym.perception.ransac import fit_circle_ransac
from avsi_gym.scene.builder import vessel_frame

MM = 1e-3


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    Q, R = np.linalg.qr(rng.normal(size=(3, 3)))
    Q = Q * np.sign(np.diag(R))
    return Q if np.linalg.det(Q) > 0 else -Q


def random_K(rng: np.random.Generator, w: int, h: int) -> np.ndarray:
    f = rng.uniform(300.0, 3000.0)
    return np.array([[f * rng.uniform(0.95, 1.05), rng.uniform(-1, 1), rng.uniform(0.3, 0.7) * w],
                     [0.0, f, rng.uniform(0.3, 0.7) * h], [0.0, 0.0, 1.0]])


def circle_points(rng, centre, normal, radius, n, arc, noise):
    e1 = np.cross(normal, rng.normal(size=3))
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(normal, e1)
    th = rng.uniform(0.0, arc, n) + rng.uniform(0, 2 * np.pi)
    p = centre + radius * (np.cos(th)[:, None] * e1 + np.sin(th)[:, None] * e2)
    return p + rng.normal(scale=noise, size=p.shape)


def unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


# ----------------------------------------------------------------------------- RANSAC


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    radius=st.floats(3 * MM, 15 * MM),
    arc_deg=st.floats(180.0, 360.0),
    noise=st.floats(0.1 * MM, 0.3 * MM),
    outlier_fraction=st.floats(0.0, 0.4),
    n_on=st.integers(1500, 3000),  # fewer points on a 3 mm half circle miss 2 deg by noise alone
)
def test_ransac_recovers_random_circles(seed, radius, arc_deg, noise, outlier_fraction, n_on):
    rng = np.random.default_rng(seed)
    centre = rng.uniform(-0.05, 0.05, 3)
    normal = unit(rng.normal(size=3))
    on = circle_points(rng, centre, normal, radius, n_on, np.radians(arc_deg), noise)
    n_out = int(round(n_on * outlier_fraction / (1 - outlier_fraction)))
    out = centre + rng.uniform(-2 * radius, 2 * radius, (n_out, 3))
    pts = rng.permutation(np.vstack([on, out]))
    res = fit_circle_ransac(pts, rng, toward=centre + 0.5 * normal)
    assert res.found, res.reason
    c = res.circle
    assert np.linalg.norm(c.centre - centre) < 0.3 * MM
    assert np.degrees(np.arccos(np.clip(c.normal @ normal, -1, 1))) < 2.0
    assert abs(c.radius - radius) < 0.2 * MM
    assert res.n_inliers == res.inliers.sum() >= 0.9 * n_on
    assert res.reason == ""


def test_ransac_is_deterministic_for_a_seed():
    rng = np.random.default_rng(3)
    pts = np.vstack([circle_points(rng, np.zeros(3), unit(np.ones(3)), 7 * MM, 300, np.pi, 0.3 * MM),
                     rng.uniform(-0.02, 0.02, (200, 3))])
    a, b = (fit_circle_ransac(pts, np.random.default_rng(42)) for _ in range(2))
    assert a.found and b.found
    assert np.array_equal(a.circle.centre, b.circle.centre) and np.array_equal(a.circle.normal, b.circle.normal)
    assert a.circle.radius == b.circle.radius and np.array_equal(a.inliers, b.inliers)


def test_ransac_keeps_inlier_mask_over_the_input_with_nan_rows():
    rng = np.random.default_rng(4)
    pts = circle_points(rng, np.zeros(3), np.array([0, 0, 1.0]), 5 * MM, 100, 2 * np.pi, 0.1 * MM)
    pts[::10] = np.nan
    res = fit_circle_ransac(pts, rng, toward=np.array([0, 0, 1.0]))
    assert res.found and res.n_points == 90 and res.inliers.shape == (100,)
    assert not res.inliers[::10].any()
    assert res.circle.normal[2] > 0.99


@pytest.mark.parametrize(
    "points, kwargs, reason_part",
    [
        (np.column_stack([np.linspace(0, 0.02, 100), np.zeros(100), np.zeros(100)]), {}, "none of"),
        (np.tile([0.01, 0.02, 0.03], (100, 1)), {}, "none of"),
        (np.zeros((2, 3)), {}, "2 points"),
        (np.empty((0, 3)), {}, "0 points"),
        (np.array([]), {}, "0 points"),
        (np.full((50, 3), np.nan), {}, "0 points"),
        (np.random.default_rng(0).uniform(0, 0.1, (12, 3)), {}, "12 points, need at least 30"),
        (np.random.default_rng(1).uniform(0, 0.02, (300, 3)), {"radius_range": (2 * MM, 3 * MM)}, "best circle has"),
    ],
    ids=["collinear", "duplicates", "two", "empty", "empty-1d", "all-nan", "too-few", "noise"],
)
def test_ransac_reports_unusable_input(points, kwargs, reason_part):
    res = fit_circle_ransac(points, np.random.default_rng(0), **kwargs)
    assert not res.found and res.circle is None
    assert res.reason.startswith("rim not found") and reason_part in res.reason
    assert res.inliers.shape == (len(points),) and not res.inliers.any()


@pytest.mark.parametrize("shape", [(10, 2), (10,), (3, 3, 3)])
def test_ransac_rejects_wrong_shape(shape):
    with pytest.raises(ValueError, match="points_world"):
        fit_circle_ransac(np.zeros(shape), np.random.default_rng(0))


# ----------------------------------------------------------------------------- (de)projection


def test_project_deproject_round_trip():
    rng = np.random.default_rng(5)
    H, W = 60, 80
    K = random_K(rng, W, H)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = random_rotation(rng), rng.uniform(-1, 1, 3)
    # Random pixels at random depths -> world points; they must project back to those pixels.
    depth = rng.uniform(0.2, 2.0, (H, W)).astype(np.float32)
    depth[rng.random((H, W)) < 0.2] = 0.0
    depth[rng.random((H, W)) < 0.1] = np.nan
    mask = rng.random((H, W)) < 0.5
    p_cam = deproject(mask, depth, K)
    keep = mask & (depth > 0)
    assert len(p_cam) == keep.sum()
    p_world = cam_to_world(p_cam, T)
    uv, z = project(p_world, K, T)
    v, u = np.nonzero(keep)
    np.testing.assert_allclose(uv, np.column_stack([u, v]), atol=1e-9)
    np.testing.assert_allclose(z, depth[keep], atol=1e-9)
    # And world points -> pixels -> world points, exactly, when depth holds the projected z.
    p_world = T[:3, 3] + rng.uniform(0.1, 1.0, (50, 3)) @ T[:3, :3].T
    uv, z = project(p_world, K, T)
    K_shift = K.copy()
    K_shift[:2, 2] -= uv[0]  # put point 0 on pixel (0, 0) to test a single pixel exactly
    m = np.zeros((1, 1), bool)
    m[0, 0] = True
    back = cam_to_world(deproject(m, np.array([[z[0]]]), K_shift), T)
    np.testing.assert_allclose(back[0], p_world[0], atol=1e-9)


def test_project_marks_points_behind_camera():
    uv, z = project(np.array([[0, 0, -1.0], [0, 0, 1.0]]), np.eye(3), np.eye(4))
    assert np.isnan(uv[0]).all() and z[0] == -1.0 and np.array_equal(uv[1], [0, 0])


# ----------------------------------------------------------------------------- RGBDFrame


def good_arrays(H: int = 40, W: int = 60) -> dict:
    rng = np.random.default_rng(6)
    T = np.eye(4)
    T[:3, :3] = random_rotation(rng)
    return {"rgb": np.zeros((H, W, 3), np.uint8), "depth": np.full((H, W), 0.5),
            "K": np.array([[100.0, 0, W / 2], [0, 100.0, H / 2], [0, 0, 1]]), "T_world_cam": T}


def test_rgbd_frame_converts_depth():
    a = good_arrays()
    a["depth"][0, 0] = np.nan
    f = RGBDFrame.from_arrays(**a)
    assert f.depth.dtype == np.float32 and f.depth[0, 0] == 0.0 and f.depth[1, 1] == np.float32(0.5)
    assert f.shape == (40, 60) and not f.valid[0, 0]


def _bad(field, value):
    a = good_arrays()
    a[field] = value(a[field]) if callable(value) else value
    return a


def _reflect(T):
    T = T.copy()
    T[:3, 0] *= -1
    return T


def _skew_R(T):
    T = T.copy()
    T[0, 1] += 1e-3
    return T


def _mm_T(T):
    T = T.copy()
    T[:3, 3] = [100.0, 200.0, 500.0]
    return T


@pytest.mark.parametrize(
    "field, value, match",
    [
        ("rgb", lambda x: x[..., 0], "rgb must be an"),
        ("rgb", lambda x: np.zeros((40, 60, 4), np.uint8), "alpha"),
        ("rgb", lambda x: x.astype(np.float32), "rgb must have dtype uint8.*convert"),
        ("depth", lambda x: x[:, :-1], "depth must be"),
        ("depth", lambda x: (x * 1000).astype(np.uint16), "depth must be floating"),
        ("depth", lambda x: x * 1000 + 12.3, r"depth looks like millimetres \(median 512.3\); pass metres"),
        ("depth", lambda x: np.where(np.eye(40, 60, dtype=bool), np.inf, x), "depth has 40 infinite"),
        ("depth", lambda x: np.where(np.eye(40, 60, dtype=bool), -0.1, x), "depth has 40 negative"),
        ("K", lambda x: x[:2], "K must be a"),
        ("K", lambda x: np.where(np.eye(3, dtype=bool), [-100.0, 100.0, 1.0], x), "K focal lengths"),
        ("K", lambda x: x * np.nan, "K has non-finite"),
        ("K", lambda x: x + [[0, 0, 0], [0, 0, 0], [0, 0.1, 0]], "K must be upper"),
        ("T_world_cam", lambda x: x[:3], "T_world_cam must be a"),
        ("T_world_cam", _reflect, "T_world_cam rotation has det -1"),
        ("T_world_cam", _skew_R, "T_world_cam rotation is not orthonormal"),
        ("T_world_cam", lambda x: x + np.array([[0, 0, 0, 0]] * 3 + [[0, 0, 1.0, 0]]), "T_world_cam last row"),
        ("T_world_cam", _mm_T, "T_world_cam translation.*millimetres"),
    ],
)
def test_rgbd_frame_rejects_bad_input(field, value, match):
    with pytest.raises(ValueError, match=match):
        RGBDFrame.from_arrays(**_bad(field, value))


# ----------------------------------------------------------------------------- crop_to_roi


def ramp_frame(H: int = 90, W: int = 120, depth: float = 0.5) -> RGBDFrame:
    """rgb channel 0 = 2 u, channel 1 = 2 v: resampling must keep those values where K says."""
    v, u = np.mgrid[0:H, 0:W]
    rgb = np.stack([2 * u, 2 * v, np.full_like(u, 255)], axis=-1).astype(np.uint8)
    K = np.array([[300.0, 0, 61.3], [0, 290.0, 44.1], [0, 0, 1]])
    T = np.eye(4)
    T[:3, :3] = random_rotation(np.random.default_rng(7))
    T[:3, 3] = [0.1, -0.2, 0.3]
    return RGBDFrame(rgb, np.full((H, W), depth, np.float32) + 1e-3 * u.astype(np.float32), K, T)


@pytest.mark.parametrize("size_m, out_px", [(0.04, 64), (0.04, 13), (0.2, 40)], ids=["upsample", "shrink", "pad"])
def test_crop_to_roi_keeps_geometry(size_m, out_px):
    frame = ramp_frame()
    R, t = frame.T_world_cam[:3, :3], frame.T_world_cam[:3, 3]
    p_world_centre = t + R @ np.array([0.01, 0.005, 0.5])
    crop = crop_to_roi(frame, p_world_centre, size_m, out_px)
    assert crop.rgb.shape == (out_px, out_px, 3) and crop.depth.shape == (out_px, out_px)
    assert np.array_equal(crop.T_world_cam, frame.T_world_cam)
    # The centre lands in the middle of the crop.
    uv_c, _ = project(p_world_centre[None], crop.K, crop.T_world_cam)
    n_src_min = np.rint(size_m * 290.0 / 0.5)  # the window's side in source pixels, along y
    assert np.all(np.abs(uv_c[0] - (out_px - 1) / 2) <= 0.5 * out_px / n_src_min + 1e-9)
    # Every crop pixel centre, taken back to the source through the two K's, finds the ramp value it holds.
    j, i = np.mgrid[0:out_px, 0:out_px]
    inner = (slice(2, -2), slice(2, -2))
    p_cam = np.column_stack([i[inner].ravel(), j[inner].ravel(), np.ones(j[inner].size)]) @ np.linalg.inv(crop.K).T
    uv_src, _ = project(cam_to_world(0.5 * p_cam, frame.T_world_cam), frame.K, frame.T_world_cam)
    inside = (uv_src[:, 0] > 1) & (uv_src[:, 0] < 118) & (uv_src[:, 1] > 1) & (uv_src[:, 1] < 88)
    err = crop.rgb[inner].reshape(-1, 3)[inside, :2] - 2 * uv_src[inside]
    # A half-pixel slip of K would shift every value by 1 level; uint8 fixed-point
    # resampling alone is off by up to ~0.65 (area averaging of a ramp is its centre value).
    assert np.abs(err).max() < 0.75 and np.abs(err.mean(axis=0)).max() < 0.25
    # Depth is resampled nearest: only source values, from the source pixel under each centre
    # (ties, exactly between two source pixels, left out: floating point decides those).
    tie = np.abs(np.abs(uv_src[inside] % 1.0 - 0.5)) < 1e-6
    iu, iv = np.floor(uv_src[inside] + 0.5).astype(int).T
    d_crop = crop.depth[inner].ravel()[inside]
    np.testing.assert_array_equal(d_crop[~tie.any(axis=1)], frame.depth[iv, iu][~tie.any(axis=1)])
    assert np.isin(crop.depth[crop.depth > 0], frame.depth).all()


def test_crop_to_roi_pads_outside_the_image():
    frame = ramp_frame()
    R, t = frame.T_world_cam[:3, :3], frame.T_world_cam[:3, 3]
    # A point projecting onto the image's left edge: the left half of the ROI is padding.
    p_cam = 0.5 * np.linalg.inv(frame.K) @ np.array([0.0, 45.0, 1.0])
    crop = crop_to_roi(frame, t + R @ p_cam, 0.02, 20)
    assert (crop.depth[:, :9] == 0).all() and (crop.rgb[:, :9] == 0).all()
    assert (crop.depth[:, 11:] > 0).all()


def test_crop_to_roi_rejects_points_behind_and_outside():
    frame = ramp_frame()
    R, t = frame.T_world_cam[:3, :3], frame.T_world_cam[:3, 3]
    with pytest.raises(ValueError, match="behind the camera"):
        crop_to_roi(frame, t + R @ np.array([0, 0, -0.5]), 0.02, 20)
    with pytest.raises(ValueError, match="outside the image"):
        crop_to_roi(frame, t + R @ np.array([1.0, 0, 0.5]), 0.02, 20)


# ----------------------------------------------------------------------------- the simulator's camera


def opencv_K(K: np.ndarray, width: int, height: int) -> np.ndarray:
    """The sim's K in OpenCV's pixel-index-is-centre convention.

    ``camera.camera_intrinsics`` puts the principal point at ``W/2, H/2``,
    MuJoCo's pixel-edge convention: half a pixel (0.5 mm at 0.5 m, 320x200)
    off what deprojection assumes. Shift it unless camera.py already does.
    """
    K = K.copy()
    if K[0, 2] == width / 2 and K[1, 2] == height / 2:
        K[:2, 2] -= 0.5
    return K


@pytest.fixture(scope="module")
def sim_view():
    env = gym.make("AVSI/Dilation-v0", noise=False, vessel_angle_deg=30, perception="oracle")
    env.reset(seed=0)
    u = env.unwrapped
    frames = u.camera_frames()
    R, _ = vessel_frame(u.scene)
    view = {"frames": frames, "axis": R[:, 2], "rim": u.sim.rim_points().copy(), "vessel": u.scene.vessel}
    env.close()
    return view


def _vessel_world_points(view, K):
    f = view["frames"]
    frame = RGBDFrame(f.rgb, f.depth, K, f.T_world_cam)
    return cam_to_world(deproject(f.segmentation == VESSEL, frame.depth, frame.K), frame.T_world_cam)


def test_sim_vessel_pixels_deproject_onto_the_vessel(sim_view):
    f, vessel = sim_view["frames"], sim_view["vessel"]
    p_world = _vessel_world_points(sim_view, opencv_K(f.K, f.depth.shape[1], f.depth.shape[0]))
    assert len(p_world) > 100
    d = p_world - sim_view["rim"].mean(axis=0)
    along = d @ sim_view["axis"]
    radial = np.linalg.norm(d - along[:, None] * sim_view["axis"], axis=1)
    # Between the rim bead's inner surface and the tube's outer surface, below the rim.
    inner, outer = 0.5 * vessel.rim_inner_diameter, 0.5 * vessel.inner_diameter + vessel.wall_thickness
    assert np.all(radial > inner - 0.5 * MM) and np.all(radial < outer + 0.5 * MM)
    assert np.all(along < 0.5 * MM) and np.all(along > -vessel.free_length - 1 * MM)


def _fit_top_rim(view, K):
    p_world = _vessel_world_points(view, K)
    rim_centre = view["rim"].mean(axis=0)
    top = p_world[(p_world - rim_centre) @ view["axis"] > -1 * MM]  # selected with the true axis: a test shortcut
    return fit_circle_ransac(top, np.random.default_rng(0), min_inliers=20, toward=view["frames"].T_world_cam[:3, 3])


def test_sim_top_rim_ransac_finds_the_rim(sim_view):
    f = sim_view["frames"]
    res = _fit_top_rim(sim_view, opencv_K(f.K, f.depth.shape[1], f.depth.shape[0]))
    assert res.found, res.reason
    rim = sim_view["rim"]
    assert np.linalg.norm(res.circle.centre - rim.mean(axis=0)) < 0.3 * MM
    assert abs(res.circle.radius - np.linalg.norm(rim - rim.mean(axis=0), axis=1).mean()) < 0.3 * MM
    assert np.degrees(np.arccos(res.circle.normal @ sim_view["axis"])) < 3.0


def test_sim_K_is_opencv_convention(sim_view):
    """camera_intrinsics puts the principal point at ((W-1)/2, (H-1)/2): with MuJoCo's W/2
    (pixel-edge convention) the rim centre came out ~0.5 mm off at 320x200."""
    res = _fit_top_rim(sim_view, sim_view["frames"].K)
    assert res.found and np.linalg.norm(res.circle.centre - sim_view["rim"].mean(axis=0)) < 0.3 * MM
