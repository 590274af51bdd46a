"""``avsi-dvrk replay RUN_DIR``: what a run did, as text and as one overview image.

It prints the run's summary (status, ticks, time, the perceived rim, refusals,
commands) and writes ``RUN_DIR/overview.png``: the first camera frame with the
perceived rim circle, grasp point and fixed points drawn over it, and the
measured (thin) and commanded (thick) tip paths of both arms projected through
the same calibration, beside the depth image. Nothing here needs ROS or a robot.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from avsi_gym.dvrk.camera import CameraFrame
from avsi_gym.dvrk.sim_bench import verdict_line
from avsi_gym.perception.deproject import project

COLOURS = {"psm1": (230, 60, 60), "psm2": (60, 110, 240), "rim": (40, 220, 40), "fixed": (250, 200, 0)}  # RGB
SCALE_TO_PX = 640
"""The overview's frame is drawn this many pixels high."""


def read_run(run_dir: Path) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    summary_path, log_path = run_dir / "summary.json", run_dir / "log.jsonl"
    if not log_path.is_file():
        raise FileNotFoundError(f"{run_dir} is not a run folder: no log.jsonl")
    summary = json.loads(summary_path.read_text()) if summary_path.is_file() else {"status": "unfinished (no summary.json)"}
    return summary, [json.loads(line) for line in log_path.read_text().splitlines() if line.strip()]


def describe(summary: dict[str, Any], events: list[dict[str, Any]]) -> list[str]:
    ticks = [e for e in events if e["event"] == "tick"]
    commands = [c for e in ticks for c in e["commands"]]
    lines = [
        f"status: {summary.get('status')}: {summary.get('detail', '')}",
        f"{'DRY RUN, ' if summary.get('dry_run') else ''}{len(ticks)} ticks, policy time {summary.get('policy_time_s', 0):.2f} s, "
        f"wall {summary.get('wall_time_s', 0):.1f} s, final stage {summary.get('stage')}",
    ]
    timing = summary.get("tick_timing")
    if timing:
        lines.append(tick_timing_line(timing))
    est = summary.get("estimate")
    if est:
        lines.append(f"rim: found {est['found']}, centre {np.round(np.multiply(est['centre'], 1e3), 1).tolist()} mm, radius {est['radius'] * 1e3:.2f} mm")
    for arm in ("psm1", "psm2"):
        kinds = [c["kind"] for c in commands if c["arm"] == arm]
        lines.append(f"{arm}: {kinds.count('servo_cp')} servo_cp, {kinds.count('move_jaw')} jaw commands")
    for r in summary.get("refusals", []):
        lines.append(f"refused: {r['arm']} {r['command']} by rule {r['rule']}: {r['detail']}")
    if "verdict" in summary:  # runs logged before verdicts were kept have none
        lines.append(f"verdict: {verdict_line(summary)}")
    return lines


def tick_timing_line(timing: dict[str, Any]) -> str:
    """The ticks' timing (``runner.tick_timing``) in one line."""
    work, interval = timing["work_ms"], timing.get("interval_ms") or {}
    text = (f"ticks every {timing['period_ms']:g} ms: work p50 {work['p50']:.1f}, p90 {work['p90']:.1f}, p99 {work['p99']:.1f}, "
            f"max {work['max']:.1f} ms ({timing['work_over_period']} over the period, {timing.get('paced', 0)} paced to the speed limits)")  # fmt: skip
    if interval:
        text += f"; interval p50 {interval['p50']:.1f}, max {interval['max']:.1f} ms ({timing['late']} late)"
    return text


def overview(run_dir: Path, events: list[dict[str, Any]], summary: dict[str, Any]) -> np.ndarray:
    """The overview image (RGB uint8)."""
    perception = next((e for e in events if e["event"] == "perception"), None)
    if perception is None:
        raise FileNotFoundError(f"{run_dir}: the log has no perception record (the run ended before it)")
    frame = CameraFrame.load(run_dir / perception["frame"])
    T_world_cam, K = np.asarray(perception["T_world_cam"]), np.asarray(perception["K"])
    s = SCALE_TO_PX / frame.rgb.shape[0]
    img = cv2.resize(frame.rgb, None, fx=s, fy=s, interpolation=cv2.INTER_NEAREST).copy()

    def px(p_world: np.ndarray) -> np.ndarray:
        uv, _ = project(np.atleast_2d(p_world), K, T_world_cam)
        return uv * s + (s - 1) / 2  # pixel centres of the upscaled image

    def polyline(p_world: np.ndarray, colour, thickness: int, closed: bool = False) -> None:
        uv = px(p_world)
        uv = uv[np.isfinite(uv).all(axis=1)]
        if len(uv) > 1:
            cv2.polylines(img, [np.round(uv).astype(np.int32)], closed, colour, thickness, cv2.LINE_AA)

    est = perception["estimate"]
    if est["found"]:
        c, n, r = (np.asarray(est[k]) for k in ("centre", "normal", "radius"))
        a = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
        a /= np.linalg.norm(a)
        b = np.cross(n, a)
        t = np.linspace(0, 2 * np.pi, 96, endpoint=False)[:, None]
        polyline(c + r * (np.cos(t) * a + np.sin(t) * b), COLOURS["rim"], 2, closed=True)
        cv2.drawMarker(img, tuple(np.round(px(est["grasp_point"])[0]).astype(int)), COLOURS["rim"], cv2.MARKER_CROSS, 18, 2)
    for p in est["fixed_points"]:
        cv2.drawMarker(img, tuple(np.round(px(p)[0]).astype(int)), COLOURS["fixed"], cv2.MARKER_SQUARE, 14, 2)
    ticks = [e for e in events if e["event"] == "tick"]
    for arm in ("psm1", "psm2"):
        measured = np.array([e["measured"][arm]["p_world"] for e in ticks]) if ticks else np.zeros((0, 3))
        commanded = np.array([c["p_world"] for e in ticks for c in e["commands"] if c["arm"] == arm and c["kind"] == "servo_cp"])
        if len(measured):
            polyline(measured, COLOURS[arm], 1)
        if len(commanded):
            polyline(commanded, COLOURS[arm], 3)
    cv2.putText(img, f"{summary.get('status')}  {len(ticks)} ticks", (8, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.7, (255, 255, 255), 2, cv2.LINE_AA)
    depth = frame.depth
    valid = depth > 0
    lo, hi = (np.percentile(depth[valid], [2, 98]) if valid.any() else (0.0, 1.0))
    grey = np.where(valid, np.clip((depth - lo) / max(hi - lo, 1e-6), 0, 1) * 255, 0).astype(np.uint8)
    depth_img = cv2.resize(cv2.cvtColor(grey, cv2.COLOR_GRAY2RGB), (img.shape[1], img.shape[0]), interpolation=cv2.INTER_NEAREST)
    return np.concatenate([img, depth_img], axis=1)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="avsi-dvrk replay", description=__doc__.split("\n\n")[0])
    parser.add_argument("run_dir", type=Path, metavar="RUN_DIR")
    parser.add_argument("--out", type=Path, default=None, help="overview image (default RUN_DIR/overview.png)")
    args = parser.parse_args(argv)
    try:
        summary, events = read_run(args.run_dir)
        print("\n".join(describe(summary, events)))
        image = overview(args.run_dir, events, summary)
    except FileNotFoundError as exc:
        print(f"avsi-dvrk replay: {exc}", file=sys.stderr)
        return 1
    out = args.out or args.run_dir / "overview.png"
    cv2.imwrite(str(out), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    print(f"overview: {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
