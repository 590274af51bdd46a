"""Docstring tables shared by the env modules (one source for the three envs)."""

ARM_ACTION_TABLE = """
| index | action (per driven arm)      | range   | maps to                                                        |
|-------|------------------------------|---------|----------------------------------------------------------------|
| 0-2   | tip translation x, y, z      | [-1, 1] | world-frame setpoint step of `a * max_speed * control_dt` (m)  |
| 3-5   | tip rotation vector x, y, z  | [-1, 1] | world-frame rotation of `a * max_angular_speed * control_dt` (rad) |
| 6     | jaw                          | [-1, 1] | jaw angle goal: -1 closed (-20 deg) ... +1 open (60 deg), rate-limited |

Values outside [-1, 1] are clipped; NaN or infinite values raise `ValueError`.
The setpoint stays inside the arm's workspace box and within 5 mm of the
measured tip (the dVRK faults rather than winding up tracking error). With the
defaults, `max_speed` = 0.025 m/s, `max_angular_speed` = 1 rad/s and
`control_dt` = 0.04 s.
"""

OBSERVATION_TABLE = """
| index | observation                     | unit | frame  | source |
|-------|---------------------------------|------|--------|--------|
| 0-2   | rim circle centre `c_p`         | m    | world  | perception, once at reset |
| 3-5   | rim circle unit normal `c_n`    | -    | world  | perception (toward the camera) |
| 6     | rim circle radius `r`           | m    | -      | perception |
| 7-9   | grasp point `g`                 | m    | world  | grasp plan: on the circle, equidistant from the fixed points, long arc |
| 10-12 | fixed (holder) point 1          | m    | world  | perception |
| 13-15 | fixed (holder) point 2          | m    | world  | perception |
| 16    | rim found                       | 0/1  | -      | perception (0: elements 0-9 are zeros; the episode is a failure D) |
| 17-19 | PSM1 tip position               | m    | world  | arm kinematics (includes calibration error) |
| 20-23 | PSM1 tip orientation quaternion | -    | world  | (w, x, y, z), w >= 0 |
| 24    | PSM1 jaw angle                  | rad  | -      | measured |
| 25-27 | PSM2 tip position               | m    | world  | arm kinematics (includes calibration error) |
| 28-31 | PSM2 tip orientation quaternion | -    | world  | (w, x, y, z), w >= 0; PSM2's tip frame is the shunt's |
| 32    | PSM2 jaw angle                  | rad  | -      | measured |
| 33-35 | stage one-hot                   | -    | -      | dilation, insertion, release |
| 36    | shunt outer diameter            | m    | -      | known to the robot |
| 37    | elapsed time / time limit       | -    | -      | in [0, 1] |
"""

INFO_TABLE = """
| key            | meaning |
|----------------|---------|
| `is_success`   | the paper's success (set when the episode ends) |
| `failure_mode` | `"D"` dilation failure, `"S"` shunt insertion failure, `None` |
| `trial_time_s` | simulated seconds since the end of the reset settle (to the verdict: see `early_verdict`) |
| `stage`        | `"dilation"`, `"insertion"` or `"release"` |
| `peak_strain`  | largest engineering strain of any vessel wall edge so far |
| `sim_unstable` | the physics diverged; the episode was truncated |
| `perception`   | how the rim was estimated: mode, rim found, rim points, RANSAC inliers, reason when not found |
| `rim_grasped`, `shunt_held`, `dilation_pull_m`, `contacts`, `events`, `outcome` | diagnostics; a judged `outcome` also says how its retract and settle ended (`verdict_rule`: `"full settle"`, `"at rest"`, `"out of reach"` or `"dilation failure"`) and after how long (`retract_s`) |
"""

CONSTRUCTOR_TABLE = """
| argument           | default    | meaning |
|--------------------|------------|---------|
| `shunt_od_mm`      | 14.0       | shunt outer diameter, 4-15 mm (paper: 8, 14) |
| `vessel_angle_deg` | 0.0        | vessel tilt about world x, 0-45 deg (paper: 0, 15, 30) |
| `perception`       | `"unet"`   | the paper's pipeline on the rendered RGBD frame (segmentation, deprojection, RANSAC): `"unet"` (RGB weights), `"unet-gray"` (grayscale twin); `"oracle"`: the true rim seen through the depth noise |
| `randomize`        | False      | domain randomisation: angle U(0, 30) deg, OD U(8, 14) mm, latex stiffness x U(0.8, 1.25), friction x U(0.8, 1.2) |
| `grid_fraction`    | 0.0        | in [0, 1], with `randomize` (needs it when > 0): the share of episodes whose angle and OD are instead drawn from the paper's Table I grid ({0, 15, 30} deg x {8, 14} mm), the range's hard edges |
| `noise`            | True       | the paper's error sources: depth noise, arm calibration, rim irregularity, holder jitter |
| `render_mode`      | None       | `"rgb_array"`, `"depth_array"` (metres) or `"rgbd_tuple"` from the paper's camera |
| `width`, `height`  | None       | render resolution, integers up to 1920 x 1200 (None: the scene's, 320 x 200 by default) |
| `control_dt`       | 0.04       | seconds per `step`, a whole multiple of the physics step (4 ms), at most 0.2 |
| `time_limit_s`     | None       | simulated seconds before truncation, at least `control_dt` (None: the env's default) |
| `scene`            | None       | a full `avsi_gym.scene.SceneSpec` to start from |
| `tool_tracker_error_mm` | 0.0   | >= 0, with `noise` (needs it when > 0): per-axis standard deviation of the error added to each `measure_tool_offset()` and `measure_jaw_offset()` (a real tool tracker's; 0: the simulator's own, within about 0.02 mm); its `expected` shrinks the measurement by what that error implies (with `tool_tracking="renderer"` only) |
| `shunt_grasp`      | `"exact"`  | where the shunt sits in PSM2's jaw: `"exact"` where the controller expects it (the paper's Table I); `"handoff"` as a hand-off leaves it, drawn per episode (`avsi_gym.scene.shunt_grasp`: slid along its axis, off-centre across the jaw, tilted) |
| `tool_tracking`    | `"renderer"` | how `measure_tool_offset()`, `measure_jaw_offset()` and `measure_shunt_grasp()` measure: `"renderer"` the simulator's render-and-compare on its own segmentation and the true placement (privileged); `"network"` the camera tool tracker (the tool network, the camera's depth with clear PVC's failures, render-and-compare; not privileged: `avsi_gym.envs.tool_tracking`), once per episode. The scripted controller built for such an env corrects its insertion by the tracked placement |
| `early_verdict`    | True       | end the final retract and settle once its verdict is decided (`avsi_gym.envs.base.VerdictWatch`): a failure D at the release, a shunt out of the vessel's reach for good, or the shunt and vessel at rest with the success test clear. `is_success` and `failure_mode` are the full settle's (trial for trial in every one checked: all 1,000 of a Table I run, 280 traced; `docs/simulation.md`); `trial_time_s` and the outcome's enclosure figures are those at the earlier verdict. False: always the full lift, home and 0.5 s settle. `Dilation-v0` judges without a retract and refuses False |
"""

ARGUMENT_CHECKS = """
Every argument is checked when the env is made: flags must be `bool` (not `"no"` or 0),
numbers real and finite (not `bool`, not strings) and within the range above, strings
one of those listed, `scene` a `SceneSpec`. A wrong type raises `TypeError`, a value out of
range `ValueError`, each naming the argument. `reset(seed=...)` takes None or a
non-negative integer (NumPy's too, not `bool`) and no `options`.
"""

VALIDATION_HISTORY = """* v0, later: every constructor argument, the reset seed and the action are validated,
      so arguments that were silently replaced or ignored now raise, naming the argument:
      `time_limit_s=0` (was the default), negative, NaN or infinite limits (truncated at once or
      never), `width=0`/`height=0` (was the default), non-bool flags (`noise="no"` turned noise
      on), strings or bools for numbers, `grid_fraction > 0` without `randomize` and
      `tool_tracker_error_mm > 0` without `noise` (both ignored), `dilate=False` outside
      `Insertion-v0` (ignored), `reset(seed=True)` (was seed 1), non-empty reset `options`
      (ignored), and complex, bool, object or string actions (cast or refused with an unclear
      message). Valid arguments give the same episodes as before, bit for bit."""

TIME_LIMIT_HISTORY = """* v0, later: registered with `max_episode_steps` (`avsi_gym.EPISODE_STEPS`: the default
      `time_limit_s` over the default `control_dt`, 250, 625 and 750 steps), so `gym.make` wraps the
      env in Gymnasium's `TimeLimit` and `env.spec.max_episode_steps` is set. The env's own time limit
      stays, as a guard and for the verdict: it truncates on the same step (no episode changes; one
      that terminates on that very step is now `truncated` as well), it gives the trial its failure
      mode (`TimeLimit` alone would leave `failure_mode` None), and it holds where `TimeLimit` does
      not: envs built from the class, `Insertion-v0` (whose reset's dilation runs on its clock, so
      it truncates sooner) and another `time_limit_s` or `control_dt` (`env.unwrapped.time_limit_steps`;
      for a longer limit pass `max_episode_steps=` that to `gym.make` too: reset warns when it may be missing)."""

EARLY_VERDICT_HISTORY = """* v0, later: `early_verdict` (True by default) ends the final retract and settle once its
      verdict is decided. Outcomes are unchanged: the same `is_success` and `failure_mode` as the
      full settle in every trial checked (all 1,000 of a Table I run, 280 traced: `docs/simulation.md`); `trial_time_s`
      is shorter by the settle it skips (2.6 s in the median), and its `enclosed_fraction` and the
      outcome's other enclosure figures are read at the verdict. `early_verdict=False` is the
      full settle, as before, bit for bit."""
