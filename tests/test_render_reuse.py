"""The env's renderers outlive an episode (``avsi_gym.camera.rebind``): each reset compiles a new
model, and a renderer made for the last one renders the new one bit for bit as a new renderer
would, in colour, depth and segmentation; a model with other render assets gets a new renderer."""

from __future__ import annotations

import gymnasium as gym
import mujoco
import numpy as np

import avsi_gym  # noqa: F401
from avsi_gym.camera import rebind, render_frames
from avsi_gym.envs.base import CAMERA, ROI_CAMERA


def _same(a, b) -> bool:
    return all(np.array_equal(getattr(a, f), getattr(b, f)) for f in ("rgb", "depth", "segmentation"))


def test_kept_renderers_render_each_new_episode_as_new_ones_would():
    env = gym.make("AVSI/ShuntInsertion-v0", shunt_od_mm=14, vessel_angle_deg=30, perception="oracle")
    base = env.unwrapped
    try:
        env.reset(seed=0)
        cam = base.scene.camera
        kept = {CAMERA: base._get_renderer(), ROI_CAMERA: base._get_renderer(ROI_CAMERA, cam.roi_px, cam.roi_px)}
        for seed in (1, 2, 3):
            env.reset(seed=seed)
            model, data = base.sim.model, base.sim.data
            for camera, renderer in kept.items():
                assert base._get_renderer(camera, renderer.height, renderer.width) is renderer  # kept, not remade
                fresh = mujoco.Renderer(model, renderer.height, renderer.width)
                try:
                    assert _same(render_frames(renderer, model, data, camera), render_frames(fresh, model, data, camera)), (seed, camera)
                finally:
                    fresh.close()
    finally:
        env.close()


_XML = """<mujoco><visual><quality shadowsize="{shadow}"/></visual>
<asset><texture name="grid" type="2d" builtin="checker" width="{tex}" height="{tex}" rgb1="1 1 1" rgb2="0 0 0"/>
<material name="grid" texture="grid"/></asset>
<worldbody><light pos="0 0 2"/><camera name="cam" pos="0 -1 1" xyaxes="1 0 0 0 0.7 0.7"/>
<geom type="plane" size="1 1 0.1" material="grid"/><body pos="0 0 {z}"><freejoint/><geom size="0.1"/></body></worldbody></mujoco>"""


def test_a_model_with_other_render_assets_is_not_rebound():
    first = mujoco.MjModel.from_xml_string(_XML.format(shadow=1024, tex=64, z=0.2))
    renderer = mujoco.Renderer(first, 64, 64)
    try:
        moved = mujoco.MjModel.from_xml_string(_XML.format(shadow=1024, tex=64, z=0.4))  # the same assets elsewhere
        assert rebind(renderer, moved)
        data = mujoco.MjData(moved)
        mujoco.mj_forward(moved, data)
        fresh = mujoco.Renderer(moved, 64, 64)
        assert _same(render_frames(renderer, moved, data, "cam"), render_frames(fresh, moved, data, "cam"))
        fresh.close()
        assert not rebind(renderer, mujoco.MjModel.from_xml_string(_XML.format(shadow=2048, tex=64, z=0.2)))  # other shadow map
        assert not rebind(renderer, mujoco.MjModel.from_xml_string(_XML.format(shadow=1024, tex=32, z=0.2)))  # other texture
    finally:
        renderer.close()
