"""Perception captures of the simulator: the painted rim band, visible and UV light.

The paper labelled its rim with LUV: the rim of the phantom is painted with a
UV-fluorescent paint, each scene is photographed twice, under visible light and
under UV light, and the label is the colour-thresholded UV image. Here the paint
is a band of capsules along the rim ring (the rolled bead the camera sees as
"the rim"), added to the rendered scene only (physics never sees it):

* visible light: the band is a faint, random tint of the latex (the dried paint
  is nearly clear), so a network must find the rim mostly by its shape;
* UV light: every light is a dim violet, all surfaces are darkened, and only
  the band emits a bright green glow;
* ground truth: MuJoCo's segmentation of the band geoms.

So the label noise of the LUV step (glow bleeding past the band, dark shadowed
paint, sensor noise) is measured against the ground truth, not assumed.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import cv2
import mujoco
import numpy as np

from avsi_gym.camera import camera_extrinsics, camera_intrinsics

ROI_CAMERA = "rim_cam"
BAND_RADIUS = 0.9e-3
"""Radius of the painted band around the rim ring's centreline: the 1.5 mm rim
bead plus a thin coat of paint."""
PAINTED_RIM_THICKNESS = 2.0 * BAND_RADIUS
"""What a pipeline looking at the simulator should take as the rim's thickness."""
BAND_OBJID = 1_000_000
"""Object id given to the band geoms so segmentation tells them apart."""
UV_GLOW_RGB = (0.25, 1.0, 0.35)
"""Colour of the fluorescent glow (a green-emitting UV paint)."""
EDGE_JUMP = 2e-3
"""A depth step larger than this inside a 3x3 window counts as an edge the
projector's pattern cannot resolve."""
UV_THRESHOLD_HSV = ((40, 80, 70), (90, 255, 255))
"""OpenCV HSV range (H 0-180) that the LUV step keeps as paint."""


@dataclass(frozen=True)
class Appearance:
    """How the scene looks in one capture; drawn per sample by the data generator."""

    paint_tint: float = 0.15
    """Blend of the latex colour toward white where the paint is (0 invisible)."""
    uv_ambient: float = 0.06
    """Brightness of the violet UV lamp on unpainted surfaces."""
    glow: float = 1.0
    """Brightness of the fluorescence (a thin coat glows less)."""


@dataclass(frozen=True)
class PerceptionCapture:
    """One capture of the region of interest around the vessel."""

    rgb: np.ndarray  # (H, W, 3) uint8, visible light
    depth: np.ndarray  # (H, W) float32, metres along the optical axis, noise-free
    band_gt: np.ndarray | None  # (H, W) bool, pixels where the painted band is the nearest surface
    K: np.ndarray  # (3, 3)
    T_world_cam: np.ndarray  # (4, 4), OpenCV axes
    uv: np.ndarray | None = None  # (H, W, 3) uint8, UV light


def _band_colour(model: mujoco.MjModel, tint: float) -> np.ndarray:
    latex = model.mat_rgba[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_MATERIAL, "latex")].copy()
    latex[:3] = (1.0 - tint) * latex[:3] + tint * np.ones(3)
    return latex


def add_rim_band(scene: mujoco.MjvScene, rim_ring: np.ndarray, rgba: np.ndarray, emission: float = 0.0) -> None:
    """Append one capsule per rim segment to an updated scene (closed loop)."""
    n = len(rim_ring)
    if scene.ngeom + n > scene.maxgeom:
        raise RuntimeError(f"scene has room for {scene.maxgeom} geoms, the rim band needs {n} more")
    for j in range(n):
        g = scene.geoms[scene.ngeom]
        mujoco.mjv_initGeom(g, mujoco.mjtGeom.mjGEOM_CAPSULE, np.zeros(3), np.zeros(3), np.zeros(9), rgba.astype(np.float32))
        mujoco.mjv_connector(g, mujoco.mjtGeom.mjGEOM_CAPSULE, BAND_RADIUS, rim_ring[j], rim_ring[(j + 1) % n])
        g.emission = emission
        g.objtype = mujoco.mjtObj.mjOBJ_UNKNOWN
        g.objid = BAND_OBJID
        g.segid = scene.ngeom
        g.category = mujoco.mjtCatBit.mjCAT_DECOR
        scene.ngeom += 1


def painted_rim(model: mujoco.MjModel, rim_ring: np.ndarray, appearance: Appearance = Appearance()) -> Callable[[mujoco.MjvScene], None]:
    """A ``decorate`` for a capture of any camera: the rim's painted band under visible light."""
    rgba = _band_colour(model, appearance.paint_tint)
    return lambda scene: add_rim_band(scene, rim_ring, rgba)


def _darken_for_uv(scene: mujoco.MjvScene, ambient: float) -> None:
    """Dim violet lamps, every surface dark: what a UV photograph looks like."""
    violet = np.array([0.55, 0.3, 1.0], dtype=np.float32)
    for i in range(scene.nlight):
        light = scene.lights[i]
        light.diffuse = violet * ambient * 4.0
        light.ambient = violet * ambient
        light.specular = violet * ambient
    for i in range(scene.ngeom):
        g = scene.geoms[i]
        g.rgba[:3] = 0.5 * g.rgba[:3] + 0.5 * violet * 0.5
        g.emission = 0.0
        g.specular = 0.0
        g.reflectance = 0.0


def capture(
    renderer: mujoco.Renderer,
    model: mujoco.MjModel,
    data: mujoco.MjData,
    rim_ring: np.ndarray,
    appearance: Appearance = Appearance(),
    *,
    with_uv: bool = False,
    with_ground_truth: bool = True,
    camera: str = ROI_CAMERA,
    decorate: Callable[[mujoco.MjvScene], None] | None = None,
) -> PerceptionCapture:
    """Visible (and optionally UV) images, depth and the band's ground truth.

    ``decorate`` adds render-only geoms (distractors) to the scene of every pass.
    """
    band_rgba = _band_colour(model, appearance.paint_tint)

    def update() -> None:
        renderer.update_scene(data, camera=camera)
        if decorate is not None:
            decorate(renderer.scene)

    update()
    add_rim_band(renderer.scene, rim_ring, band_rgba)
    rgb = renderer.render().copy()
    renderer.enable_depth_rendering()
    depth = renderer.render().astype(np.float32)
    renderer.disable_depth_rendering()
    band_gt = None
    if with_ground_truth:
        renderer.enable_segmentation_rendering()
        band_gt = renderer.render()[..., 0] == BAND_OBJID
        renderer.disable_segmentation_rendering()

    uv = None
    if with_uv:
        update()
        headlight = model.vis.headlight
        saved = (headlight.ambient.copy(), headlight.diffuse.copy(), headlight.specular.copy())
        headlight.ambient[:] = headlight.diffuse[:] = headlight.specular[:] = 0.0
        try:
            _darken_for_uv(renderer.scene, appearance.uv_ambient)
            glow = np.array([*UV_GLOW_RGB, 1.0]) * np.array([appearance.glow] * 3 + [1.0])
            add_rim_band(renderer.scene, rim_ring, glow, emission=1.0)
            uv = renderer.render().copy()
        finally:
            headlight.ambient[:], headlight.diffuse[:], headlight.specular[:] = saved

    h, w = depth.shape
    K = camera_intrinsics(model, camera, w, h)
    return PerceptionCapture(rgb, depth, band_gt, K, camera_extrinsics(data, camera), uv)


def luv_label(uv: np.ndarray) -> np.ndarray:
    """The LUV step: colour-threshold the UV image (RGB uint8) into a paint mask."""
    hsv = cv2.cvtColor(uv, cv2.COLOR_RGB2HSV)
    lo, hi = UV_THRESHOLD_HSV
    mask = cv2.inRange(hsv, np.array(lo, np.uint8), np.array(hi, np.uint8))
    # A 3x3 opening removes isolated sensor-noise pixels, as a photographer's threshold would.
    mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    return mask > 0


def structured_light_depth(
    depth: np.ndarray, rng: np.random.Generator, sigma_at_half_metre: float, dropout: float = 0.01
) -> np.ndarray:
    """Depth as a structured-light camera returns it (metres, 0 = missing).

    Noise grows with the square of the range (triangulation); pixels at depth
    discontinuities lose their pattern and come back empty, as do a few random
    ones (specular glints, dark spots).
    """
    depth = np.asarray(depth, dtype=np.float32)
    noisy = depth + rng.normal(size=depth.shape).astype(np.float32) * sigma_at_half_metre * (depth / 0.5) ** 2
    missing = depth_edges(depth)
    missing |= rng.random(depth.shape) < dropout
    noisy[missing] = 0.0
    return noisy


def depth_edges(depth: np.ndarray) -> np.ndarray:
    """Pixels at a depth discontinuity (a jump over ``EDGE_JUMP`` within 3x3), where a
    structured-light camera loses its pattern and returns no depth."""
    depth = np.asarray(depth, dtype=np.float32)
    local_max = cv2.dilate(depth, np.ones((3, 3), np.uint8))
    local_min = cv2.erode(depth, np.ones((3, 3), np.uint8))
    return (local_max - local_min) > EDGE_JUMP
