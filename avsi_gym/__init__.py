"""avsi-gym: automated vascular shunt insertion with a simulated dVRK.

Importing the package registers the environments::

    import gymnasium as gym
    import avsi_gym

    env = gym.make("AVSI/ShuntInsertion-v0", shunt_od_mm=14, vessel_angle_deg=30)
"""

import os

# Headless machines render through EGL; set before mujoco is first imported.
os.environ.setdefault("MUJOCO_GL", "egl")

from gymnasium.envs.registration import register  # noqa: E402

__version__ = "0.1.0"

ENV_IDS = ("AVSI/Dilation-v0", "AVSI/Insertion-v0", "AVSI/ShuntInsertion-v0")

register(id="AVSI/Dilation-v0", entry_point="avsi_gym.envs.dilation:DilationEnv")
register(id="AVSI/Insertion-v0", entry_point="avsi_gym.envs.insertion:InsertionEnv")
register(id="AVSI/ShuntInsertion-v0", entry_point="avsi_gym.envs.shunt_insertion:ShuntInsertionEnv")
