from avsi_gym.envs import _docs
from avsi_gym.envs.base import AVSIEnv


class InsertionEnv(AVSIEnv):
    __doc__ = f"""
    ## Description
    The insertion stage: the rim has been grasped and dilated by the paper's
    scripted dilation (run by the env during `reset`, with the same noise), or
    left alone with `dilate=False`. The agent drives PSM2, which holds the shunt,
    to insert it and release it; it also drives PSM1 (holding the rim), whose
    release is part of the paper's insertion.

    ## Action space
    `Box(-1, 1, (14,), float32)`: PSM1 (0-6) then PSM2 (7-13).
    {_docs.ARM_ACTION_TABLE}
    ## Observation space
    `Box(low, high, (38,), float64)`, positions within +-1 m of the world origin:
    {_docs.OBSERVATION_TABLE}
    ## Rewards
    1 when the episode ends in success, else 0 (sparse).

    ## Episode end
    Once PSM2 has released the shunt and PSM1's jaw is open, the env retracts
    both arms (lift 15 mm, then home), lets the scene settle for 0.5 s and
    applies the paper's success test: terminated (with `early_verdict`, as
    soon as that verdict is decided). Truncated after
    `time_limit_s` = 25 s or if the physics diverges.

    ## Info
    {_docs.INFO_TABLE}
    ## Arguments
    {_docs.CONSTRUCTOR_TABLE}
    | `dilate`           | True       | start from the scripted dilation (False: the no-dilation ablation); the other envs refuse False |
    {_docs.ARGUMENT_CHECKS}
    ## Version history
    * v0: initial release. `tool_tracker_error_mm` added later, 0 by default (no change).
      `shunt_grasp` and `tool_tracking` added later, `"exact"` and `"renderer"` by default (no change).
      `measure_jaw_offset()` (PSM1's calibration error, by its jaw in the camera's frame at the start)
      added later, with the scene's `jaw_cam` and named `psm*_wrist` geoms (physics and other renders unchanged).
    {_docs.VALIDATION_HISTORY}
    {_docs.TIME_LIMIT_HISTORY}
    {_docs.EARLY_VERDICT_HISTORY}
    """

    task = "insertion"
    default_time_limit_s = 25.0
