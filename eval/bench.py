"""Speed benchmarks of avsi-gym: ``avsi-bench sim`` and ``avsi-bench perception``.

``sim`` runs full scripted trials in this process, one after another, and measures
how fast the simulation runs: the real-time factor (simulated seconds of the trial
per wall-clock second of the episode loop), control and physics steps per second,
and the contact count sampled after every control step. ``env.reset`` (model
compilation and the settle) is timed separately as ``reset_wall_s`` and is not part
of the episode wall time. Trial seeds are those of ``avsi-eval table1 --seed S``.

The issue's requirement: on ``dilation_screw/0deg/14mm`` the median real-time
factor is at least 3 (aim: 10). ``sim`` uses oracle perception, so it measures
the physics alone.

**The env against bare physics, on the same trial.** Every trial is also run a
second time, recorded, and its physics replayed bare, so that the env layer's
overhead is a ratio measured in one bench run (issue 27's target: ``env_over_bare`` >=
0.95 on every cell):

1. *Timed run*: the trial as above, with nothing recorded; its episode wall time
   gives ``real_time_factor``, exactly as before this comparison existed.
2. *Recorded run*: the same trial again (same seed: a trial is deterministic), this
   time with ``mujoco.mj_step`` wrapped by a :class:`StepRecorder` from the end of
   ``reset`` on. Before each call on the sim's own ``MjData`` it records ``nstep``
   and whatever the env changed since the last call among the inputs it can write:
   all of MjData's user inputs (``ctrl``, ``qfrc_applied``, ``xfrc_applied``,
   ``eq_active``, ``mocap_pos``, ``mocap_quat``, ``userdata``) and MjModel's
   equality arrays (``eq_*``). ``avsi_gym.sim.AVSISim`` writes ``ctrl`` (the arms'
   servo targets), ``eq_active`` (PSM1's grasp weld of a rim vertex on and off,
   PSM2's weld to the shunt off), ``eq_data`` (the grasp's anchor) and
   ``eq_solref`` (the shunt weld's fading stiffness); the vessel's deformable state
   is MuJoCo's own (flex vertex dofs in ``qpos``/``qvel``) and is only read. The
   recorder also checks that the physics state itself (``qpos``, ``qvel``,
   ``act``, the solver's warm start, time, ...) is at each call what the last call
   left (``replay_state_writes``: 0 when nothing else writes it; if something did,
   the write is recorded and replayed too), and that no other MjModel array
   changed over the episode (``replay_untracked_model_fields``: empty). Its cost
   is in this run only, which is not timed: the timed run's wall time carries no
   recording overhead at all. The two runs must end in the same state bit for bit
   (``rerun_identical``), or the recording would be of another trial.
3. *Bare replay*: a fresh ``MjData`` of a copy of the model as it was at the
   start of the episode loop, set to the loop's start state (``mj_setState``,
   ``mjSTATE_INTEGRATION``: warm start included), then only the recorded input
   writes and ``mujoco.mj_step`` calls, timed: ``bare_wall_s`` and
   ``bare_real_time_factor``. ``env_over_bare`` is the env's real-time factor over
   the bare one (the bare wall time over the env's: the same simulated seconds).
   ``replay_exact`` says the replay ended with the env's final ``qpos`` and
   ``qvel`` bit for bit (``replay_max_abs_diff`` the largest difference in
   ``qpos``, 0 when exact), so the ratio compares the same physics. MuJoCo's warm
   start is part of the state set, so exactness is expected, and is what is found.

``env_over_bare`` divides two wall times taken in two runs, so it carries both
runs' noise: on a shared machine the same trial's bare replay varies by 10-20%
from run to run, and a single trial's ratio with it (a median over few trials
is still coarse). ``physics_share`` is the same quantity from one run: the
fraction of the recorded run's episode loop, less the recorder's own measured
bookkeeping, spent inside ``mj_step``. It equals ``env_over_bare`` where the
physics runs as fast inside the env as bare, and is stable to 1-2% from run to
run; were the two to disagree by more than the noise, the env would be slowing the
physics itself (for instance by evicting its data from the caches between steps).

The env's wall time includes what a user's episode loop pays besides the physics:
the policy (scripted), ``env.step``'s controller, grasp and stage logic, the
stability checks, and the bench's own contact count per step (a read of
``data.ncon``).

``perception`` times the rim pipeline per frame on one CPU thread: segmentation
(the network, with its pre/post-processing), deprojection and RANSAC + least
squares, separately and end to end, on perception frames of held-out scenes
(rendering them is timed apart and not counted). Aim: <= 50 ms end to end.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import platform
import statistics
import time
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np

from avsi_gym.cli import positive_int
from eval.table1 import cells_arg
from eval.trial import TABLE1_CELLS, Cell, make_env, make_policy, run_episode, trial_seed

REQUIRED = {"cell": "dilation_screw/0deg/14mm", "real_time_factor_min": 3.0, "aim": 10.0}
DEFAULT_CELLS = ("dilation_screw/0deg/14mm", "dilation_screw/0deg/8mm", "no_dilation/0deg/14mm")


BARE_TARGET = {"env_over_bare_min": 0.95}
"""Issue 27's target: the env's real-time factor within 5% of bare physics' on every cell."""

_MJ_STEP = mujoco.mj_step
"""MuJoCo's own ``mj_step``, whatever :class:`StepRecorder` puts in its place."""
_INTEGRATION = int(mujoco.mjtState.mjSTATE_INTEGRATION)
_USER = int(mujoco.mjtState.mjSTATE_USER)
PHYSICS_STATE = _INTEGRATION & ~_USER
"""Everything ``mj_step`` integrates or carries over (qpos, qvel, act, warm start, time, plugin,
plasticity, history): the state no one but MuJoCo should write during an episode."""
DATA_INPUTS = ("ctrl", "qfrc_applied", "xfrc_applied", "eq_active", "mocap_pos", "mocap_quat", "userdata")
"""MjData's inputs (``mjSTATE_USER``): what a caller may set between physics steps."""


def _model_inputs(model: mujoco.MjModel) -> tuple[str, ...]:
    """MjModel's arrays the env changes between physics steps: the equality constraints' (grasp
    anchors, the shunt weld's fading stiffness). Any other change is reported, not replayed."""
    return tuple(k for k in dir(model) if k.startswith("eq_") and isinstance(getattr(model, k), np.ndarray))


def _model_arrays(model: mujoco.MjModel) -> dict[str, np.ndarray]:
    return {k: v.copy() for k in dir(model) if not k.startswith("_") and isinstance(v := getattr(model, k), np.ndarray)}


def _get_state(model: mujoco.MjModel, data: mujoco.MjData, spec: int) -> np.ndarray:
    state = np.empty(mujoco.mj_stateSize(model, spec))
    mujoco.mj_getState(model, data, state, spec)
    return state


def _same(a: np.ndarray, b: np.ndarray) -> bool:
    """Bit for bit (``==`` would take -0.0 for 0.0)."""
    return a.shape == b.shape and a.tobytes() == b.tobytes()


class StepRecorder:
    """Stands in for ``mujoco.mj_step`` (:meth:`install`) and records, call by call on one
    MjData, ``nstep`` and the inputs the caller wrote since the previous call, so that the
    same physics can be replayed bare (:func:`replay`). It only reads the sim."""

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        self.model, self.data = model, data
        self.start_model = copy.copy(model)  # mj_copyModel: the model as the episode loop starts
        self.start_state = _get_state(model, data, _INTEGRATION)
        self.start_time = float(data.time)
        self._model_start = _model_arrays(model)
        self._model_fields = _model_inputs(model)
        self._prev = {("data", k): getattr(data, k).copy() for k in DATA_INPUTS}
        self._prev.update({("model", k): getattr(model, k).copy() for k in self._model_fields})
        self._physics = _get_state(model, data, PHYSICS_STATE)
        self._buf = np.empty_like(self._physics)
        self.calls: list[tuple[int, tuple[tuple[str, str, np.ndarray], ...]]] = []
        self.state_writes = 0
        self.physics_s = 0.0  # wall time inside MuJoCo's mj_step on our data
        self.overhead_s = 0.0  # wall time of this recorder's own bookkeeping around it
        self.foreign_calls = 0  # mj_step on any other MjData (or on ours with another model)

    def __call__(self, m: mujoco.MjModel, d: mujoco.MjData, nstep: int = 1) -> None:
        if d is not self.data or m is not self.model:
            self.foreign_calls += 1
            return _MJ_STEP(m, d, nstep)
        entered = time.perf_counter()
        writes = []
        mujoco.mj_getState(m, d, self._buf, PHYSICS_STATE)
        if not _same(self._buf, self._physics):
            self.state_writes += 1
            writes.append(("state", "", self._buf.copy()))
        for (owner, name), prev in self._prev.items():
            now = getattr(d if owner == "data" else m, name)
            if not _same(now, prev):
                value = now.copy()
                self._prev[owner, name] = value
                writes.append((owner, name, value))
        self.calls.append((int(nstep), tuple(writes)))
        start = time.perf_counter()
        _MJ_STEP(m, d, nstep)
        end = time.perf_counter()
        mujoco.mj_getState(m, d, self._physics, PHYSICS_STATE)
        self.physics_s += end - start
        self.overhead_s += time.perf_counter() - entered - (end - start)

    def install(self) -> None:
        mujoco.mj_step = self

    @staticmethod
    def uninstall() -> None:
        mujoco.mj_step = _MJ_STEP

    def untracked_model_fields(self) -> list[str]:
        """MjModel arrays, other than the recorded ones, that differ now from the loop's start."""
        tracked = set(self._model_fields)
        return sorted(k for k, v in self._model_start.items()
                      if k not in tracked and not _same(getattr(self.model, k), v))  # fmt: skip


def replay(recorder: StepRecorder) -> dict[str, Any]:
    """The recorded episode's physics, bare: a fresh MjData of a copy of the model at the loop's
    start, set to its start state, then only the recorded writes and ``mj_step`` calls (timed)."""
    model = copy.copy(recorder.start_model)
    data = mujoco.MjData(model)
    mujoco.mj_setState(model, data, recorder.start_state, _INTEGRATION)
    views: dict[tuple[str, str], np.ndarray] = {}
    plan = []
    for nstep, writes in recorder.calls:
        bound = []
        for owner, name, value in writes:
            if owner == "state":
                bound.append((None, value))
            else:
                key = (owner, name)
                if key not in views:
                    views[key] = getattr(data if owner == "data" else model, name)
                bound.append((views[key], value))
        plan.append((nstep, tuple(bound)))
    step, set_state = _MJ_STEP, mujoco.mj_setState
    start = time.perf_counter()
    for nstep, writes in plan:
        for view, value in writes:
            if view is None:
                set_state(model, data, value, PHYSICS_STATE)
            else:
                view[...] = value
        step(model, data, nstep)
    wall = time.perf_counter() - start
    return {"wall_s": wall, "sim_s": float(data.time) - recorder.start_time, "qpos": data.qpos.copy(),
            "qvel": data.qvel.copy(), "mj_step_calls": len(plan), "physics_steps": sum(n for n, _ in plan),
            "input_writes": sum(len(w) for _, w in plan)}  # fmt: skip


class TimedReset(gym.Wrapper):
    """Records the wall time of the last ``reset`` so the episode loop can be timed without it;
    with ``record``, installs a :class:`StepRecorder` on the new sim once ``reset`` is done."""

    reset_wall_s: float = 0.0
    recorder: StepRecorder | None = None

    def __init__(self, env: gym.Env, record: bool = False) -> None:
        super().__init__(env)
        self.record = record

    def reset(self, **kwargs):
        start = time.perf_counter()
        out = self.env.reset(**kwargs)
        if self.record:  # its set-up (copies of the model and the state) counts as reset, not as the episode
            sim = self.env.unwrapped.sim
            self.recorder = StepRecorder(sim.model, sim.data)
            self.recorder.install()
        self.reset_wall_s = time.perf_counter() - start
        return out


def _run(cell: Cell, seed: int, policy: str, record: bool) -> dict[str, Any]:
    """One trial of ``cell``: the episode loop's wall time, its outcome and final state."""
    env = TimedReset(make_env(cell, perception="oracle"), record=record)
    contacts: list[int] = []
    try:
        agent = make_policy(policy, env, cell.experiment)
        start = time.perf_counter()
        info, steps = run_episode(env, agent, seed, on_step=lambda e: contacts.append(e.unwrapped.sim.contact_count()))
        total = time.perf_counter() - start
        StepRecorder.uninstall()
        sim = env.unwrapped.sim
        return {"info": info, "steps": steps, "wall_s": max(total - env.reset_wall_s, 1e-9), "reset_wall_s": env.reset_wall_s,
                "contacts": contacts, "timestep": float(sim.model.opt.timestep), "frame_skip": int(env.unwrapped.frame_skip),
                "qpos": sim.data.qpos.copy(), "qvel": sim.data.qvel.copy(), "recorder": env.recorder}  # fmt: skip
    finally:
        StepRecorder.uninstall()
        env.close()


def _outcome(info: dict[str, Any]) -> tuple:
    return info["is_success"], info["failure_mode"], info["trial_time_s"], info["peak_strain"], info["events"], info["outcome"]


def bench_trial(cell: Cell, seed: int, policy: str = "scripted") -> dict[str, Any]:
    """One full trial of ``cell``: its timings and contact statistics, and the same trial's
    physics replayed bare (the module docstring says how)."""
    timed = _run(cell, seed, policy, record=False)
    recorded = _run(cell, seed, policy, record=True)
    recorder = recorded["recorder"]
    bare = replay(recorder)
    info, wall, timestep, steps = timed["info"], timed["wall_s"], timed["timestep"], timed["steps"]
    sim_s = float(info["trial_time_s"])
    bare_wall = max(bare["wall_s"], 1e-9)
    exact = _same(bare["qpos"], recorded["qpos"]) and _same(bare["qvel"], recorded["qvel"])
    contacts = timed["contacts"]
    return {
        "seed": seed,
        "is_success": bool(info["is_success"]),
        "failure_mode": info["failure_mode"],
        "sim_s": sim_s,
        "wall_s": wall,
        "reset_wall_s": timed["reset_wall_s"],
        "control_steps": steps,
        # The final step also retracts and settles, so count physics steps from the sim clock.
        "physics_steps": int(round(sim_s / timestep)),
        "frame_skip": timed["frame_skip"],
        "control_steps_per_s": steps / wall,
        "physics_steps_per_s": sim_s / timestep / wall,
        "real_time_factor": sim_s / wall,
        "contacts_mean": statistics.fmean(contacts) if contacts else 0.0,
        "contacts_max": max(contacts, default=0),
        "bare_wall_s": bare_wall,
        "bare_real_time_factor": bare["sim_s"] / bare_wall,
        "env_over_bare": (sim_s / wall) / (bare["sim_s"] / bare_wall),
        # In the recorded run: the share of its episode loop (less the recorder's own time) spent in mj_step.
        "physics_share": recorder.physics_s / max(recorded["wall_s"] - recorder.overhead_s, 1e-9),
        "replay_exact": exact,
        "replay_max_abs_diff": float(np.abs(bare["qpos"] - recorded["qpos"]).max(initial=0.0)),
        "replay_physics_steps": bare["physics_steps"],
        "replay_mj_step_calls": bare["mj_step_calls"],
        "replay_input_writes": bare["input_writes"],
        "replay_state_writes": recorder.state_writes,
        "replay_untracked_model_fields": recorder.untracked_model_fields(),
        # The recorded run is the timed one again: same outcome, same final state bit for bit.
        "rerun_identical": _outcome(recorded["info"]) == _outcome(info)
        and _same(recorded["qpos"], timed["qpos"]) and _same(recorded["qvel"], timed["qvel"]),
    }


def summarize_cell(trials: list[dict[str, Any]]) -> dict[str, Any]:
    med = lambda key: statistics.median(t[key] for t in trials)  # noqa: E731
    return {
        "median_real_time_factor": med("real_time_factor"),
        "median_bare_real_time_factor": med("bare_real_time_factor"),
        "median_env_over_bare": med("env_over_bare"),
        "min_env_over_bare": min(t["env_over_bare"] for t in trials),
        "median_physics_share": med("physics_share"),
        "replay_exact": all(t["replay_exact"] for t in trials),
        "replay_max_abs_diff": max(t["replay_max_abs_diff"] for t in trials),
        "rerun_identical": all(t["rerun_identical"] for t in trials),
        "median_control_steps_per_s": med("control_steps_per_s"),
        "median_physics_steps_per_s": med("physics_steps_per_s"),
        "median_sim_s": med("sim_s"),
        "median_wall_s": med("wall_s"),
        "median_bare_wall_s": med("bare_wall_s"),
        "median_reset_wall_s": med("reset_wall_s"),
        "contacts_mean": statistics.fmean(t["contacts_mean"] for t in trials),
        "contacts_max": max(t["contacts_max"] for t in trials),
        "trials": len(trials),
        "successes": sum(t["is_success"] for t in trials),
        "per_trial": trials,
    }


def machine_info() -> dict[str, Any]:
    return {
        "cpu_count": os.cpu_count(),
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "python": platform.python_version(),
        "mujoco": mujoco.__version__,
    }


def run_sim(cells: Sequence[Cell], trials: int, seed: int) -> dict[str, Any]:
    results = {c.key: summarize_cell([bench_trial(c, trial_seed(seed, c, i)) for i in range(trials)]) for c in cells}
    required = results.get(REQUIRED["cell"])
    return {
        "benchmark": "sim",
        "seed": seed,
        "trials_per_cell": trials,
        "required": dict(REQUIRED),
        "meets_required": None if required is None
        else required["median_real_time_factor"] >= REQUIRED["real_time_factor_min"],
        "median_real_time_factor": {k: v["median_real_time_factor"] for k, v in results.items()},
        "median_bare_real_time_factor": {k: v["median_bare_real_time_factor"] for k, v in results.items()},
        "median_env_over_bare": {k: v["median_env_over_bare"] for k, v in results.items()},
        "median_physics_share": {k: v["median_physics_share"] for k, v in results.items()},
        "bare_target": dict(BARE_TARGET),
        "meets_bare_target": all(v["median_env_over_bare"] >= BARE_TARGET["env_over_bare_min"] for v in results.values()),
        "replay_exact": all(v["replay_exact"] for v in results.values()),
        "rerun_identical": all(v["rerun_identical"] for v in results.values()),
        "cells": results,
        "machine": machine_info(),
    }


def format_table(report: dict[str, Any]) -> str:
    head = (f"{'cell':<26} {'RTF':>6} {'bareRTF':>7} {'env/bare':>8} {'mj_share':>8} {'ctrl/s':>7} {'phys/s':>8} "
            f"{'cont.mean':>9} {'cont.max':>8} {'success':>8}")  # fmt: skip
    rows = [head, "-" * len(head)]
    for key, c in report["cells"].items():
        rows.append(f"{key:<26} {c['median_real_time_factor']:>6.2f} {c['median_bare_real_time_factor']:>7.2f} "
                    f"{c['median_env_over_bare']:>8.3f} {c['median_physics_share']:>8.3f} "
                    f"{c['median_control_steps_per_s']:>7.1f} {c['median_physics_steps_per_s']:>8.0f} "
                    f"{c['contacts_mean']:>9.1f} {c['contacts_max']:>8d} "
                    f"{c['successes']:>4}/{c['trials']:<3}")
    req, ok = report["required"], report["meets_required"]
    verdict = "not run" if ok is None else ("met" if ok else "NOT met")
    bare_verdict = "met" if report["meets_bare_target"] else "NOT met"
    diff = max(c["replay_max_abs_diff"] for c in report["cells"].values())
    exact = "bit for bit on every trial" if report["replay_exact"] else f"NOT exact, largest qpos difference {diff:.3g}"
    if not report["rerun_identical"]:
        exact += "; the recorded rerun did NOT reproduce the timed trial"
    m = report["machine"]
    rows += ["", f"RTF = median real-time factor (sim s / wall s); required on {req['cell']}: "
             f">= {req['real_time_factor_min']:g} (aim {req['aim']:g}): {verdict}",
             f"bareRTF = the same trials' mj_step sequence replayed bare; env/bare = median of RTF / bareRTF per trial, "
             f"target >= {report['bare_target']['env_over_bare_min']:g} on every cell: {bare_verdict}; "
             f"replay final state: {exact}",
             "mj_share = median share of the env's episode loop spent in mj_step (one run; env/bare without "
             "the noise of comparing two runs)",
             f"machine: {m['cpu_count']} CPUs, {m['platform']}, mujoco {m['mujoco']}, python {m['python']}"]
    return "\n".join(rows)


PERCEPTION_AIM_MS = 50.0


def run_perception(model: str, frames: int, seed: int) -> dict[str, Any]:
    import numpy as np
    import torch

    from avsi_gym.perception.pipeline import RimPerception
    from avsi_gym.perception.render import PAINTED_RIM_THICKNESS
    from avsi_gym.perception.segmenter import load_segmenter

    torch.set_num_threads(1)
    pipeline = RimPerception(load_segmenter(model), rim_thickness=PAINTED_RIM_THICKNESS)
    env = make_env(Cell("dilation_screw", 0.0, 14.0), perception="oracle")
    timings: dict[str, list[float]] = {"render": [], "segmentation": [], "deprojection": [], "ransac": [], "total": [],
                                       "tool_offset": [], "jaw_offset": []}  # fmt: skip
    found, errors = 0, {"tool_offset": [], "jaw_offset": []}
    try:
        for i in range(frames + 1):  # frame 0 warms up the renderer and the network
            env.reset(seed=seed + i)
            base = env.unwrapped
            start = time.perf_counter()
            frame = base.perception_frame()
            render_s = time.perf_counter() - start
            result = pipeline.run(frame, base.sim.holder_points(), np.random.default_rng(i))
            measured = {}
            for key, measure, arm in (("tool_offset", base.measure_tool_offset, "psm2"),
                                      ("jaw_offset", base.measure_jaw_offset, "psm1")):  # fmt: skip
                start = time.perf_counter()
                estimate = measure(np.random.default_rng(i))
                measured[key] = (time.perf_counter() - start, estimate.offset - base.sim.arms[arm].calibration_offset)
            if i == 0:
                continue
            for key, (seconds, error) in measured.items():
                timings[key].append(seconds)
                errors[key].append(float(np.abs(error).max()))
            found += result.estimate.found
            timings["render"].append(render_s)
            for key in ("segmentation", "deprojection", "ransac", "total"):
                timings[key].append(result.timings_s[key])
        height, width = frame.shape
    finally:
        env.close()
    return {
        "benchmark": "perception",
        "model": model,
        "frames": frames,
        "resolution": f"{width}x{height}",
        "threads": torch.get_num_threads(),
        "median_ms": {k: 1e3 * statistics.median(v) for k, v in timings.items()},
        "p90_ms": {k: 1e3 * float(np.percentile(v, 90)) for k, v in timings.items()},
        "aim_total_ms": PERCEPTION_AIM_MS,
        "meets_aim": 1e3 * statistics.median(timings["total"]) <= PERCEPTION_AIM_MS,
        "rim_found": found,
        "tool_offset_max_error_mm": 1e3 * max(errors["tool_offset"]),
        "jaw_offset_max_error_mm": 1e3 * max(errors["jaw_offset"]),
        "note": "render is the simulator's capture, not part of the pipeline's total; tool_offset and jaw_offset are "
                "AVSIEnv.measure_tool_offset and measure_jaw_offset (PSM2's and PSM1's calibration errors, "
                "render-and-compare), not part of it either",
        "machine": machine_info(),
    }


def format_perception(report: dict[str, Any]) -> str:
    rows = [f"rim pipeline, {report['resolution']}, {report['threads']} thread, {report['frames']} frames, model {report['model']}"]
    for key, ms in report["median_ms"].items():
        rows.append(f"  {key:<13} median {ms:7.1f} ms   p90 {report['p90_ms'][key]:7.1f} ms")
    verdict = "met" if report["meets_aim"] else "NOT met"
    rows.append(f"aim: total <= {report['aim_total_ms']:g} ms: {verdict}; rim found in {report['rim_found']}/{report['frames']}")
    rows.append(f"tool offset (PSM2's calibration error, once per episode; not in the total): "
                f"largest error {report['tool_offset_max_error_mm']:.3f} mm over the {report['frames']} frames")
    rows.append(f"jaw offset (PSM1's, once per episode; not in the total): "
                f"largest error {report['jaw_offset_max_error_mm']:.3f} mm")
    return "\n".join(rows)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="avsi-bench", description="Speed benchmarks of avsi-gym.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="command")
    sim = sub.add_parser("sim", help="real-time factor of full scripted trials, single process",
                         description="Run full scripted trials in this process and report how fast the sim runs.")
    sim.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    sim.add_argument("--trials", type=positive_int, default=3, help="trials per cell (default: 3)")
    sim.add_argument("--cells", type=cells_arg, default=None,
                     help=f"comma-separated cell keys or prefixes (default: {','.join(DEFAULT_CELLS)})")
    sim.add_argument("--seed", type=int, default=0, help="base seed, as 'avsi-eval table1 --seed' (default: 0)")
    per = sub.add_parser("perception", help="per-frame latency of the rim pipeline, one thread",
                         description="Time segmentation, deprojection and RANSAC per frame on one CPU thread.")
    per.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    per.add_argument("--frames", type=positive_int, default=20, help="frames to time (default: 20)")
    per.add_argument("--model", default="unet", help="unet, unet-gray or a model file (default: unet)")
    per.add_argument("--seed", type=int, default=0, help="seed of the first scene (default: 0)")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.command == "sim":
        by_key = {c.key: c for c in TABLE1_CELLS}
        cells = args.cells or [by_key[k] for k in DEFAULT_CELLS]
        report = run_sim(cells, args.trials, args.seed)
        print(json.dumps(report, indent=2) if args.json else format_table(report))
    elif args.command == "perception":
        report = run_perception(args.model, args.frames, args.seed)
        print(json.dumps(report, indent=2) if args.json else format_perception(report))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
