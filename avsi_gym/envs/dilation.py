from avsi_gym.envs import _docs
from avsi_gym.envs.base import AVSIEnv


class DilationEnv(AVSIEnv):
    __doc__ = f"""
    ## Description
    The first stage of the paper's automated vascular shunt insertion: drive
    PSM1 from its start pose to grasp the rim of the latex vessel phantom (held
    open at two points 120 deg apart) and stretch it open.

    ## Action space
    `Box(-1, 1, (7,), float32)`: PSM1 only. PSM2 holds the shunt still.
    {_docs.ARM_ACTION_TABLE}
    ## Observation space
    `Box(low, high, (38,), float64)`, positions within +-1 m of the world origin:
    {_docs.OBSERVATION_TABLE}
    ## Rewards
    1 when the episode ends in success, else 0 (sparse).

    ## Episode end
    Terminates with success once PSM1 holds the rim and has pulled the grasped
    point outward by at least 90% of the paper's 2/3 of the rim diameter.
    Truncates after `time_limit_s` = 10 s (failure D) or if the physics diverges.

    ## Info
    {_docs.INFO_TABLE}
    ## Arguments
    {_docs.CONSTRUCTOR_TABLE}{_docs.ARGUMENT_CHECKS}
    ## Version history
    * v0: initial release. `tool_tracker_error_mm` added later, 0 by default (no change).
      `shunt_grasp` and `tool_tracking` added later, `"exact"` and `"renderer"` by default (no change).
      `early_verdict` added later for the envs that retract before their verdict (here it must stay True: no change).
      `measure_jaw_offset()` (PSM1's calibration error, by its jaw in the camera's frame at the start)
      added later, with the scene's `jaw_cam` and named `psm*_wrist` geoms (physics and other renders unchanged).
    {_docs.VALIDATION_HISTORY}
    {_docs.TIME_LIMIT_HISTORY}
    """

    task = "dilation"
    active_arms = ("psm1",)
    default_time_limit_s = 10.0
