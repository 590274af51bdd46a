from avsi_gym.envs import _docs
from avsi_gym.envs.base import AVSIEnv


class ShuntInsertionEnv(AVSIEnv):
    __doc__ = f"""
    ## Description
    The whole task of the paper: PSM1 grasps and dilates the rim of the latex
    vessel phantom, PSM2 inserts the shunt (chamfer tilt, straighten, screw),
    both release; success if the shunt's leading rim ends fully enclosed by the
    vessel after both arms retract and the scene settles.

    ## Action space
    `Box(-1, 1, (14,), float32)`: PSM1 (0-6) then PSM2 (7-13).
    {_docs.ARM_ACTION_TABLE}
    ## Observation space
    `Box(low, high, (38,), float64)`, positions within +-1 m of the world origin:
    {_docs.OBSERVATION_TABLE}
    ## Rewards
    1 when the episode ends in success, else 0 (sparse).

    ## Episode end
    The stage moves from `dilation` to `insertion` when PSM2's setpoint leaves
    its start by 5 mm, and to `release` when PSM2 opens its jaw. Once PSM1's
    jaw is open too, the env retracts both arms, settles 0.5 s and judges:
    terminated (with `early_verdict`, as soon as that verdict is decided).
    Truncated after `time_limit_s` = 30 s or on divergence.

    A trial in which PSM1 closed its jaw but did not hold a dilated rim
    (pull below half of 2/3 of the diameter, or lost before the shunt was
    released) fails as `"D"`, as does a trial whose rim perception did not find;
    otherwise a shunt not enclosed fails as `"S"`.

    ## Info
    {_docs.INFO_TABLE}
    ## Arguments
    {_docs.CONSTRUCTOR_TABLE}{_docs.ARGUMENT_CHECKS}
    ## Version history
    * v0: initial release. `tool_tracker_error_mm` added later, 0 by default (no change).
      `shunt_grasp` and `tool_tracking` added later, `"exact"` and `"renderer"` by default (no change).
      `measure_jaw_offset()` (PSM1's calibration error, by its jaw in the camera's frame at the start)
      added later, with the scene's `jaw_cam` and named `psm*_wrist` geoms (physics and other renders unchanged).
    {_docs.VALIDATION_HISTORY}
    {_docs.TIME_LIMIT_HISTORY}
    {_docs.EARLY_VERDICT_HISTORY}
    """

    task = "full"
    default_time_limit_s = 30.0
