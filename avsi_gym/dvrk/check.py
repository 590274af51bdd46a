"""``avsi-dvrk check``: connect to the arms and the camera of a dvrk.yaml and report; move nothing.

It prints the calibration (where the camera and each arm's base are in the
world frame, the holders' points), then each arm's state (operating state,
homed, tip in its base frame and in the world, jaw, whether the tip is inside
its safety workspace) and one camera frame's shape, depth and intrinsics. An
unreachable master, a missing arm or a silent camera is one clear line each.
Exit status 0 when everything answered, 1 otherwise, 2 for a bad config.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from avsi_gym.dvrk.clock import Clock, open_clock
from avsi_gym.dvrk.config import DvrkConfig
from avsi_gym.dvrk.ros import Bus, add_ros_arguments


def connect_arms(config: DvrkConfig, bus: Bus, clock: Clock) -> dict:
    """A connected :class:`~avsi_gym.dvrk.crtk.CrtkArm` per arm of the config on ``bus``, stamping
    states on ``clock`` (:func:`connect`); ``ArmError`` naming the first that fails."""
    from avsi_gym.dvrk.crtk import CrtkArm

    arms = {}
    try:
        for name, arm in config.arms.items():
            arms[name] = CrtkArm.connect(name, arm.topics, bus, config.connect_timeout_s, clock=clock.now)
    except BaseException:
        for arm in arms.values():
            arm.close()
        raise
    return arms


def connect(config: DvrkConfig) -> tuple[Bus, Clock]:
    """Start the ROS node the config names and open the run's clock (:mod:`avsi_gym.dvrk.clock`);
    ``ArmError`` if either fails."""
    bus = config.open_bus()
    return bus, open_clock(bus, config.clock_topic, config.connect_timeout_s)


def _mm(v: np.ndarray) -> str:
    return "[" + ", ".join(f"{x * 1e3:7.1f}" for x in v) + "] mm"


def report_calibration(config: DvrkConfig) -> list[str]:
    T = config.T_world_cam
    tilt = math.degrees(math.asin(-float(T[2, 2])))
    lines = [f"camera: at {_mm(T[:3, 3])} in the world, looking {tilt:.0f} deg below the horizontal"]
    for name in config.arms:
        lines.append(f"{name} base: at {_mm(config.T_world_base(name)[:3, 3])} in the world")
    fixed = config.fixed_points_world
    lines.append(f"fixed points (world): {_mm(fixed[0])}, {_mm(fixed[1])} ({np.linalg.norm(fixed[0] - fixed[1]) * 1e3:.1f} mm apart)")
    return lines


def report_arm(config: DvrkConfig, name: str, arm, clock: Clock) -> tuple[bool, list[str]]:
    s = arm.state()
    age = s.age(clock.now())
    lim = config.arms[name].limits
    p = s.position
    inside = bool(((p >= lim.workspace_min) & (p <= lim.workspace_max)).all())
    ready = s.enabled and s.homed
    lines = [
        f"{name}: {s.operating_state}, homed {s.homed}, busy {s.busy}, state {age * 1e3:.0f} ms old"
        + ("" if ready else "  (enable and home it before a run: dVRK console, or 'avsi-dvrk run --home')"),
        f"  tip {_mm(p)} in its base frame, {_mm((config.T_world_base(name) @ s.T_base_tip)[:3, 3])} in the world; jaw {math.degrees(s.jaw):.1f} deg",
        f"  tip {'inside' if inside else 'OUTSIDE'} its safety workspace {_mm(lim.workspace_min)} .. {_mm(lim.workspace_max)}",
    ]
    return inside and age <= config.stale_after_s, lines


def report_camera(config: DvrkConfig, bus: Bus | None = None) -> list[str]:
    from avsi_gym.dvrk.camera import open_camera

    camera = open_camera(config.camera.backend, config.camera.options, bus)
    try:
        frame = camera.capture()
    finally:
        camera.close()
    rgbd = frame.to_rgbd(config.T_world_cam)  # validates the arrays
    valid = rgbd.depth > 0
    median = float(np.median(rgbd.depth[valid])) if valid.any() else float("nan")
    return [
        f"camera ({config.camera.backend}): {rgbd.shape[1]}x{rgbd.shape[0]}, depth valid on {valid.mean() * 100:.0f} % "
        f"(median {median:.3f} m), fx {rgbd.K[0, 0]:.1f} px"
    ]


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="avsi-dvrk check", description=__doc__.split("\n\n")[0])
    parser.add_argument("--config", type=Path, required=True)
    parser.add_argument("--no-camera", action="store_true", help="skip the camera")
    add_ros_arguments(parser, default_version=None)
    args = parser.parse_args(argv)

    from avsi_gym.dvrk.arm import ArmError
    from avsi_gym.dvrk.camera import CameraError
    from avsi_gym.dvrk.config import ConfigError, load_config, with_ros_arguments
    from avsi_gym.dvrk.crtk import CrtkArm

    try:
        config = with_ros_arguments(load_config(args.config), args)
    except ConfigError as exc:
        print(f"avsi-dvrk check: {exc}", file=sys.stderr)
        return 2
    for line in report_calibration(config):
        print(line)
    try:
        bus, clock = connect(config)
    except ArmError as exc:
        print(f"FAIL ros: {exc}")
        return 1
    print(f"ros: {bus.where}; clock: {clock.name}")
    ok = True
    for name, arm_config in config.arms.items():
        try:
            arm = CrtkArm.connect(name, arm_config.topics, bus, config.connect_timeout_s, clock=clock.now)
        except ArmError as exc:
            print(f"FAIL {name}: {exc}")
            ok = False
            continue
        try:
            good, lines = report_arm(config, name, arm, clock)
            ok &= good
            print("\n".join(lines))
        finally:
            arm.close()
    if not args.no_camera:
        try:
            print("\n".join(report_camera(config, bus)))
        except (CameraError, ValueError) as exc:
            print(f"FAIL camera: {exc}")
            ok = False
    print("check: OK (nothing was moved)" if ok else "check: problems above (nothing was moved)")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
