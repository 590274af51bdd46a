"""avsi-gym: automated vascular shunt insertion with a simulated dVRK.

Importing the package registers the environments::

    import gymnasium as gym
    import avsi_gym

    env = gym.make("AVSI/ShuntInsertion-v0", shunt_od_mm=14, vessel_angle_deg=30)
"""

import os

# Headless machines render through EGL; set before mujoco is first imported. An empty
# MUJOCO_GL (as `MUJOCO_GL= cmd` leaves it) counts as unset: mujoco would fail on it.
if not os.environ.get("MUJOCO_GL"):
    os.environ["MUJOCO_GL"] = "egl"

from gymnasium.envs.registration import register  # noqa: E402

__version__ = "0.1.0"

ENV_IDS = ("AVSI/Dilation-v0", "AVSI/Insertion-v0", "AVSI/ShuntInsertion-v0")
RESIDUAL_ENV_IDS = ("AVSI/DilationResidual-v0", "AVSI/InsertionResidual-v0", "AVSI/ShuntInsertionResidual-v0")

register(id="AVSI/Dilation-v0", entry_point="avsi_gym.envs.dilation:DilationEnv")
register(id="AVSI/Insertion-v0", entry_point="avsi_gym.envs.insertion:InsertionEnv")
register(id="AVSI/ShuntInsertion-v0", entry_point="avsi_gym.envs.shunt_insertion:ShuntInsertionEnv")

# Residual RL on the scripted controller (policies/residual.py): string entry points,
# resolved only when made, so this package never imports policies/.
register(id="AVSI/DilationResidual-v0", entry_point="policies.residual:make_residual_env", kwargs={"base_id": "AVSI/Dilation-v0"})
register(id="AVSI/InsertionResidual-v0", entry_point="policies.residual:make_residual_env", kwargs={"base_id": "AVSI/Insertion-v0"})
register(id="AVSI/ShuntInsertionResidual-v0", entry_point="policies.residual:make_residual_env", kwargs={"base_id": "AVSI/ShuntInsertion-v0"})
