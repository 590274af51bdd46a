"""The paper's RGBD camera: RGB, metric depth, segmentation, intrinsics, extrinsics.

Frames follow the OpenCV pinhole convention (x right, y down, z forward), so a
pixel ``(u, v)`` with depth ``z`` deprojects to ``p_cam = z * K^-1 [u, v, 1]``
and ``p_world = T_world_cam @ [p_cam, 1]``. MuJoCo's cameras look along their
-z axis with y up; :func:`camera_extrinsics` converts.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

BACKGROUND, VESSEL, SHUNT, INSTRUMENT, MOUNT = 0, 1, 2, 3, 4
LABELS = {BACKGROUND: "background", VESSEL: "vessel", SHUNT: "shunt", INSTRUMENT: "instrument", MOUNT: "mount"}
_MUJOCO_TO_OPENCV = np.diag([1.0, -1.0, -1.0])


@dataclass(frozen=True)
class CameraFrames:
    rgb: np.ndarray  # (H, W, 3) uint8
    depth: np.ndarray  # (H, W) float32, metres along the optical axis
    segmentation: np.ndarray  # (H, W) uint8, values in LABELS
    K: np.ndarray  # (3, 3) intrinsics, pixels
    T_world_cam: np.ndarray  # (4, 4) camera pose, OpenCV axes


def rgb_sensor_noise(rgb: np.ndarray, rng: np.random.Generator, sigma: float) -> np.ndarray:
    """``rgb`` (uint8) with the camera's Gaussian sensor noise of ``sigma`` grey levels, clipped to
    the uint8 range."""
    return np.clip(rgb + rng.normal(scale=sigma, size=rgb.shape), 0, 255).astype(np.uint8)


def camera_intrinsics(model: mujoco.MjModel, camera: str, width: int, height: int) -> np.ndarray:
    """Pinhole K of a MuJoCo camera rendered at ``width`` x ``height`` (square pixels)."""
    fovy = np.deg2rad(model.camera(camera).fovy[0])
    f = 0.5 * height / np.tan(0.5 * fovy)
    # OpenCV puts pixel (u, v)'s centre at integer coordinates, MuJoCo's image edge
    # at 0: the optical axis passes through ((W - 1) / 2, (H - 1) / 2).
    return np.array([[f, 0.0, 0.5 * (width - 1)], [0.0, f, 0.5 * (height - 1)], [0.0, 0.0, 1.0]])


def camera_extrinsics(data: mujoco.MjData, camera: str) -> np.ndarray:
    """``T_world_cam`` with OpenCV axes."""
    cam = data.camera(camera)
    T = np.eye(4)
    T[:3, :3] = cam.xmat.reshape(3, 3) @ _MUJOCO_TO_OPENCV
    T[:3, 3] = cam.xpos
    return T


def _label_table(model: mujoco.MjModel) -> np.ndarray:
    """Label of every geom, by the body it belongs to."""
    labels = np.full(model.ngeom, BACKGROUND, dtype=np.uint8)
    for g in range(model.ngeom):
        body = model.body(model.geom_bodyid[g]).name
        if body == "shunt":
            labels[g] = SHUNT
        elif body.startswith(("psm1", "psm2", "holder")):
            labels[g] = INSTRUMENT
        elif body == "vessel_mount":
            labels[g] = MOUNT
    return labels


def render_assets(model: mujoco.MjModel) -> bytes:
    """What a renderer's ``MjrContext`` uploads from ``model`` (the visual settings, textures,
    meshes, height fields, skins, materials): two models equal here render alike through one context."""
    parts = [repr(getattr(model.vis, group)).encode() for group in ("global_", "quality", "headlight", "map", "scale", "rgba")]
    for name in ("tex_type", "tex_height", "tex_width", "tex_nchannel", "tex_adr", "tex_data", "mesh_vert", "mesh_face",
                 "mesh_normal", "mesh_texcoord", "hfield_size", "hfield_data", "skin_vert", "skin_face", "mat_rgba",
                 "mat_texid", "mat_texrepeat", "mat_emission", "mat_specular", "mat_shininess", "mat_reflectance"):  # fmt: skip
        parts.append(np.ascontiguousarray(getattr(model, name)).tobytes())
    return b"".join(parts)


def rebind(renderer: mujoco.Renderer, model: mujoco.MjModel) -> bool:
    """Point ``renderer`` at ``model`` keeping its GL and render contexts, where that renders
    exactly as a new renderer would (``model`` uploads the same assets as the one it was made for);
    False where it does not, and a new renderer is needed.

    An episode compiles its own model (the rim's rest shape is random), and a new
    ``mujoco.Renderer`` costs about 0.2 s, nearly all of it the ``MjrContext``'s upload of the
    same textures and buffers again. ``mujoco.Renderer`` cannot change model, so this sets the
    two attributes ``update_scene`` reads (mujoco 4.1, pinned; ``tests/test_render_reuse.py``
    checks the frames bit for bit against a new renderer's)."""
    made_for = getattr(renderer, "_model", None)
    if made_for is None or not hasattr(renderer, "_scene"):
        raise RuntimeError("this mujoco.Renderer has no _model/_scene: mujoco's renderer changed, see avsi_gym.camera.rebind")
    if made_for is model:
        return True
    if render_assets(made_for) != render_assets(model):
        return False
    renderer._model, renderer._scene = model, mujoco.MjvScene(model, maxgeom=renderer._scene.maxgeom)
    return True


def depth_and_segmentation(renderer: mujoco.Renderer) -> tuple[np.ndarray, np.ndarray]:
    """Depth (float32, metres along the optical axis) and segmentation ((H, W, 2): object id,
    object type) passes of the scene last given to ``renderer.update_scene``."""
    renderer.enable_depth_rendering()
    depth = renderer.render().astype(np.float32)
    renderer.disable_depth_rendering()
    renderer.enable_segmentation_rendering()
    seg = renderer.render()
    renderer.disable_segmentation_rendering()
    return depth, seg


def render_frames(renderer: mujoco.Renderer, model: mujoco.MjModel, data: mujoco.MjData, camera: str) -> CameraFrames:
    """One RGB, depth and segmentation capture of ``camera``."""
    renderer.update_scene(data, camera=camera)
    rgb = renderer.render().copy()
    depth, seg = depth_and_segmentation(renderer)
    obj_id, obj_type = seg[..., 0], seg[..., 1]
    labels = np.zeros(obj_id.shape, dtype=np.uint8)
    is_geom = (obj_type == int(mujoco.mjtObj.mjOBJ_GEOM)) & (obj_id >= 0)
    labels[is_geom] = _label_table(model)[obj_id[is_geom]]
    labels[obj_type == int(mujoco.mjtObj.mjOBJ_FLEX)] = VESSEL
    h, w = depth.shape
    return CameraFrames(rgb, depth, labels, camera_intrinsics(model, camera, w, h), camera_extrinsics(data, camera))
