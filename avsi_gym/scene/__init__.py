"""Scene parameters and the MJCF builder."""

from avsi_gym.scene.builder import build_mjcf, camera_pose
from avsi_gym.scene.spec import ArmSpec, CameraSpec, NoiseSpec, SceneSpec, ShuntSpec, VesselSpec

__all__ = ["ArmSpec", "CameraSpec", "NoiseSpec", "SceneSpec", "ShuntSpec", "VesselSpec", "build_mjcf", "camera_pose"]
