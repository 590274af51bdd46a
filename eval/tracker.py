"""``avsi-eval tracker``: how well the tool tracker measures the arms and the shunt, against the truth.

    avsi-eval tracker [--episodes 200] [--seed 1000] [--labels network|renderer] [--segmenter tools|PATH]
                      [--grasp unknown|known] [--frames crops|workspace] [--json] [--out results/tracker] [--no-progress]

Each episode is a seeded reset of ``AVSI/ShuntInsertion-v0`` (the Table I conditions in turn),
whose arms start with their drawn calibration errors. With ``--grasp unknown`` (the default) the
shunt is placed in PSM2's jaw as a hand-off leaves it (:class:`~avsi_gym.scene.shunt_grasp.ShuntGrasp`,
drawn per episode); the crops ``jaw_cam`` and ``tool_cam`` are rendered as the camera gives them
(sensor noise, structured-light depth, clear PVC failures: :mod:`avsi_gym.perception.tool_camera`),
segmented by the tool network (``--labels network``) or by the renderer (``--labels renderer``,
an upper bound), and tracked (:mod:`avsi_gym.perception.tool_tracker`) from where the arms report
they are. With ``--frames workspace`` the crops are cut instead from one frame of the whole
workspace, as ``avsi-dvrk run`` does (:mod:`avsi_gym.dvrk.tool_tracking`: the frame
``avsi-dvrk sim-server`` serves, the arms' models built from their measured poses). Reported per measurement: the median, 90th percentile and found share of

- each arm's calibration error (``|estimate - truth|``, mm),
- the shunt's axis direction in the world (deg) and its leading end's position (mm), as the
  controller would place it from PSM2's reported pose and the two estimates,
- the slide, shift and tilt of the placement alone,
- the tracker's time per frame (ms, one core; segmentation included with ``--labels network``),

beside today's privileged measurement (``AVSIEnv.measure_tool_offset`` and ``measure_jaw_offset``:
the renderer's segmentation, no PVC failures, the shunt where the env holds it) on the same
episodes. Seeds 1000 and up are never used by Table I (its trial seeds come from base seeds 0-99).
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import mujoco
import numpy as np
import torch
from tqdm import tqdm

from avsi_gym.cli import positive_int
from avsi_gym.camera import rgb_sensor_noise
from avsi_gym.dvrk.tool_tracking import DvrkToolTracker
from avsi_gym.envs.base import RGB_SENSOR_SIGMA
from avsi_gym.envs.tool_tracking import believed_scene
from avsi_gym.perception.frames import RGBDFrame
from avsi_gym.perception.render import painted_rim
from avsi_gym.perception.tool import JAW_CAMERA, TOOL_CAMERA
from avsi_gym.perception.tool_camera import capture_tool_frame
from avsi_gym.perception.tool_tracker import ToolFrame, ToolTracker
from avsi_gym.scene.builder import WORKSPACE_CAMERA, workspace_camera
from avsi_gym.scene.shunt_grasp import ShuntGrasp, body_pose, place_shunt
from eval.trial import TABLE1_CELLS, make_env

DEFAULT_SEED = 1000


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="avsi-eval tracker", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    parser.add_argument("--episodes", type=positive_int, default=200, help="episodes (default 200)")
    parser.add_argument("--seed", type=int, default=DEFAULT_SEED, help=f"first episode's seed (default {DEFAULT_SEED})")
    parser.add_argument("--labels", choices=("network", "renderer"), default="network",
                        help="the tool network's classes (default) or the renderer's (an upper bound)")  # fmt: skip
    parser.add_argument("--segmenter", default="tools", help="tool segmenter: 'tools' (shipped) or a file")
    parser.add_argument("--grasp", choices=("unknown", "known"), default="unknown",
                        help="the shunt placed as a hand-off leaves it (default) or exactly where expected")  # fmt: skip
    parser.add_argument("--frames", choices=("crops", "workspace"), default="crops",
                        help="crops: the envs' (rendered around each tool); workspace: a dVRK run's (one frame "
                             "of the workspace, cut into the crops, avsi_gym.dvrk.tool_tracking)")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")
    parser.add_argument("--out", type=Path, help="also write summary.json and episodes.jsonl here")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    return parser


@dataclass
class Episode:
    """One episode's errors (mm, deg) and times (ms); None where the measurement found nothing."""

    seed: int
    errors: dict[str, float | None] = field(default_factory=dict)
    times_ms: dict[str, float] = field(default_factory=dict)


def _leading_end(T_world_shunt: np.ndarray, sim) -> np.ndarray:
    local = np.array([0.0, 0.0, sim.spec.shunt.grip_offset - sim.spec.shunt.length, 1.0])
    return (T_world_shunt @ local)[:3]


def _shunt_errors(sim, believed: mujoco.MjData, offset: np.ndarray, grasp: ShuntGrasp, T_world_shunt: np.ndarray) -> dict:
    """The shunt's pose as the controller would place it (PSM2's reported tip, moved by the
    measured calibration error, holding the shunt by the measured placement) against the truth."""
    T_tool = body_pose(believed, sim.model.body("psm2_tool").id)
    T_tool[:3, 3] += offset
    T_est = T_tool @ grasp.T_tip_shunt
    cos = float(np.clip(T_est[:3, 2] @ T_world_shunt[:3, 2], -1.0, 1.0))
    return {"shunt_axis_deg": float(np.degrees(np.arccos(cos))),
            "shunt_end_mm": 1e3 * float(np.linalg.norm(_leading_end(T_est, sim) - _leading_end(T_world_shunt, sim)))}  # fmt: skip


class LabelSource:
    """The classes of a tool frame: the network's on its noisy colour image, or the renderer's."""

    def __init__(self, kind: str, segmenter: str) -> None:
        self.kind = kind
        self.segmenter = None
        if kind == "network":
            from avsi_gym.perception.segmenter import load_segmenter

            self.segmenter = load_segmenter(segmenter)

    def __call__(self, capture, rng: np.random.Generator) -> np.ndarray:
        if self.segmenter is None:
            return capture.labels
        return self.segmenter.predict_labels(rgb_sensor_noise(capture.rgb, rng, RGB_SENSOR_SIGMA))


def _track_crops(base, actual: mujoco.MjData, believed: mujoco.MjData, rng: np.random.Generator,
                 labels: LabelSource, episode: Episode):  # fmt: skip
    """The envs' path: each crop rendered around its tool as the camera gives it, and tracked."""
    sim = base.sim
    px = base.scene.camera.roi_px
    estimates = {}
    with mujoco.Renderer(sim.model, px, px) as renderer:
        tracker = ToolTracker(sim.model, px, px)
        try:
            for arm, camera in (("psm1", JAW_CAMERA), ("psm2", TOOL_CAMERA)):
                cap = capture_tool_frame(renderer, sim.model, actual, camera, rng, base.noise.depth_sigma)
                t0 = time.perf_counter()
                frame = ToolFrame(labels(cap, rng), cap.depth, camera)
                if arm == "psm1":
                    estimates[arm] = tracker.psm1(frame, believed)
                else:
                    estimates[arm], placement = tracker.psm2(frame, believed)
                episode.times_ms[camera] = 1e3 * (time.perf_counter() - t0)
        finally:
            tracker.close()
    return estimates, placement


def _track_workspace(base, actual: mujoco.MjData, rng: np.random.Generator, episode: Episode):
    """A dVRK run's path: the workspace frame of the scene ``actual`` as the camera gives it, cut
    into the crops and tracked from the arms' measured poses (:class:`DvrkToolTracker`)."""
    sim = base.sim
    _, width, height = workspace_camera(base.scene)
    with mujoco.Renderer(sim.model, height, width) as renderer:
        cap = capture_tool_frame(renderer, sim.model, actual, WORKSPACE_CAMERA, rng, base.noise.depth_sigma,
                                 decorate=painted_rim(sim.model, sim.rim_points()))  # fmt: skip
    frame = RGBDFrame(rgb_sensor_noise(cap.rgb, rng, RGB_SENSOR_SIGMA), cap.depth, cap.K, cap.T_world_cam)
    tracker = DvrkToolTracker(base.scene)
    tracker.warm_up()  # a run compiles its model, makes its renderer and loads the network before the trial
    try:
        t0 = time.perf_counter()
        tracked = tracker.measure(frame, {n: sim.tip_pose(n) for n in ("psm1", "psm2")},
                                  {n: sim.jaw_angle(n) for n in ("psm1", "psm2")})  # fmt: skip
        episode.times_ms[WORKSPACE_CAMERA] = 1e3 * (time.perf_counter() - t0)
    finally:
        tracker.close()
    return {"psm1": tracked.psm1, "psm2": tracked.psm2}, tracked.shunt_grasp


def run_episode(index: int, seed: int, labels: LabelSource, grasp_mode: str, frames: str = "crops") -> Episode:
    """Track one episode's two crops and score them (see the module's docstring)."""
    cell = TABLE1_CELLS[index % len(TABLE1_CELLS)]
    env = make_env(cell, perception="oracle")
    try:
        env.reset(seed=seed)
        base = env.unwrapped
        sim = base.sim
        rng = np.random.default_rng(seed)
        grasp = ShuntGrasp.draw(rng) if grasp_mode == "unknown" else ShuntGrasp()
        actual = copy.copy(sim.data)
        place_shunt(sim.model, actual, grasp)
        mujoco.mj_kinematics(sim.model, actual)
        believed = believed_scene(sim, sim.data)
        episode = Episode(seed)
        if frames == "workspace":
            estimates, placement = _track_workspace(base, actual, rng, episode)
        else:
            estimates, placement = _track_crops(base, actual, believed, rng, labels, episode)
        for arm, estimate in estimates.items():
            truth = sim.arms[arm].calibration_offset
            episode.errors[f"{arm}_mm"] = 1e3 * float(np.linalg.norm(estimate.offset - truth)) if estimate.found else None
        estimate = estimates["psm2"]
        found = estimate.found and placement.found
        shunt = _shunt_errors(sim, believed, estimate.offset, placement.grasp, body_pose(actual, sim.model.body("shunt").id))
        episode.errors.update({k: (v if found else None) for k, v in shunt.items()})
        for name, value in (("slide_mm", 1e3 * (placement.grasp.along_m - grasp.along_m)),
                            ("shift_mm", 1e3 * (placement.grasp.across_m - grasp.across_m)),
                            ("tilt_deg", np.degrees(placement.grasp.tilt_rad - grasp.tilt_rad))):  # fmt: skip
            episode.errors[name] = abs(float(value)) if found else None
        for arm, measure in (("psm1", base.measure_jaw_offset), ("psm2", base.measure_tool_offset)):
            today = measure(np.random.default_rng(seed))
            error = 1e3 * float(np.linalg.norm(today.offset - sim.arms[arm].calibration_offset))
            episode.errors[f"{arm}_mm_today"] = error if today.found else None
        return episode
    finally:
        env.close()


def summarize(episodes: list[Episode]) -> dict:
    """Median, 90th percentile and found share of each error; median and 90th percentile of the times."""
    summary: dict = {"episodes": len(episodes), "errors": {}, "times_ms": {}}
    for name in episodes[0].errors:
        values = np.array([e.errors[name] for e in episodes if e.errors[name] is not None])
        summary["errors"][name] = {
            "median": float(np.median(values)) if len(values) else None,
            "p90": float(np.percentile(values, 90)) if len(values) else None,
            "found": len(values) / len(episodes),
        }
    for camera in episodes[0].times_ms:
        values = np.array([e.times_ms[camera] for e in episodes])
        summary["times_ms"][camera] = {"median": float(np.median(values)), "p90": float(np.percentile(values, 90))}
    return summary


ROWS = (
    ("PSM1 calibration error (mm)", "psm1_mm", "psm1_mm_today"),
    ("PSM2 calibration error (mm)", "psm2_mm", "psm2_mm_today"),
    ("shunt axis (deg)", "shunt_axis_deg", None),
    ("shunt leading end (mm)", "shunt_end_mm", None),
    ("placement: slide (mm)", "slide_mm", None),
    ("placement: shift across the jaw (mm)", "shift_mm", None),
    ("placement: tilt (deg)", "tilt_deg", None),
)


def _cell(stats: dict | None) -> str:
    if stats is None or stats["median"] is None:
        return "-"
    return f"{stats['median']:.3f} / {stats['p90']:.3f} / {100 * stats['found']:.1f}%"


def markdown(summary: dict, config: dict) -> str:
    errors = summary["errors"]
    lines = [f"Tool tracker, {summary['episodes']} episodes from seed {config['seed']}, labels: {config['labels']}, "
             f"grasp: {config['grasp']} (median / 90th percentile / found)", "",
             "| measurement | tracker | today's renderer segmentation (privileged) |", "|---|---|---|"]  # fmt: skip
    for title, key, today in ROWS:
        lines.append(f"| {title} | {_cell(errors.get(key))} | {_cell(errors.get(today)) if today else '-'} |")
    for camera, t in summary["times_ms"].items():
        lines.append(f"| time per {camera} frame (ms) | {t['median']:.1f} / {t['p90']:.1f} | - |")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(sys.argv[1:] if argv is None else argv)
    torch.set_num_threads(1)  # one core per frame, as the tracker's time is reported
    if args.frames == "workspace" and (args.labels, args.segmenter) != ("network", "tools"):
        print("avsi-eval tracker: error: --frames workspace tracks as a dVRK run does, with the shipped tool network "
              "(--labels network --segmenter tools)", file=sys.stderr)  # fmt: skip
        return 2
    try:
        labels = LabelSource(args.labels, args.segmenter)
    except (FileNotFoundError, ValueError) as exc:
        print(f"avsi-eval tracker: error: {exc}", file=sys.stderr)
        return 2
    bar = tqdm(range(args.episodes), desc="avsi-eval tracker", unit="episode", disable=args.no_progress)
    episodes = [run_episode(i, args.seed + i, labels, args.grasp, args.frames) for i in bar]
    config = {"episodes": args.episodes, "seed": args.seed, "labels": args.labels, "segmenter": args.segmenter,
              "grasp": args.grasp, "frames": args.frames}  # fmt: skip
    summary = {**summarize(episodes), "config": config}
    print(json.dumps(summary, indent=2) if args.json else markdown(summary, config))
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "summary.json").write_text(json.dumps(summary, indent=2))
        (args.out / "summary.md").write_text(markdown(summary, config) + "\n")
        with (args.out / "episodes.jsonl").open("w") as f:
            for e in episodes:
                f.write(json.dumps({"seed": e.seed, "errors": e.errors, "times_ms": e.times_ms}) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
