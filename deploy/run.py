"""``avsi-dvrk run``: one trial on the arms and camera of a dvrk.yaml, with a policy.

    avsi-dvrk run --config dvrk.yaml --policy scripted --dry-run
    avsi-dvrk run --config dvrk.yaml --policy scripted --confirm-each --speed-scale 0.25
    avsi-dvrk run --config dvrk.yaml --policy residual        # or a model .zip

It ends by printing the trial's verdict (against ``avsi-dvrk sim-server``: the
simulator's, success or failure mode D / S; on a robot: for the bench to judge)
and where the run's log is.

Exit status: 0 when the trial completed (a dry run: when it ran to its end
without a refusal or error), 1 otherwise, 2 for a bad config or policy.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence
from pathlib import Path

from avsi_gym.cli import non_negative_int
from avsi_gym.dvrk.ros import add_ros_arguments
from policies.scripted import EXPERIMENTS, experiment_config
from policies.shipped import DVRK_MODELS, SHIPPED_MODELS

ENV_CONTROL_DT = 0.04
"""The envs' control period: a learned model was trained on steps this long."""

_POLICY_HELP = ", ".join([
    "scripted (the paper's controller)", "scripted-rim (its insertion in the fitted rim frame)",
    *(f"{name} (shipped; a dVRK can run it)" if name in DVRK_MODELS else
      f"{name} (shipped; it observes calibration errors only the simulator measures, so it is refused here)"
      for name in SHIPPED_MODELS),
    "demo:NAME (a hand-written residual) or a model .zip",
])  # fmt: skip


def speed_scale(text: str) -> float:
    value = float(text)
    if not 0.0 < value <= 1.0:
        raise argparse.ArgumentTypeError(f"must be in (0, 1], got {value}")
    return value


def terminal_confirm(text: str) -> bool:
    """Ask on the terminal before a motion; anything but 'y' declines (and ends the run)."""
    try:
        answer = input(f"{text}\n  move? [y/N] ")
    except EOFError:
        return False
    return answer.strip().lower() in ("y", "yes")


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="avsi-dvrk run", description=__doc__.split("\n\n")[0])
    parser.add_argument("--config", type=Path, required=True, help="dvrk.yaml (see avsi_gym/dvrk/dvrk.example.yaml)")
    parser.add_argument("--policy", default="scripted", help=_POLICY_HELP)
    parser.add_argument("--experiment", choices=EXPERIMENTS, default="dilation_screw", help="the scripted controller's ablation (Table I)")
    parser.add_argument("--dry-run", action="store_true", help="compute and log everything, send nothing (with --home: the homing is logged, not sent)")
    parser.add_argument("--confirm-each", action="store_true", help="ask on the terminal before every motion")
    parser.add_argument("--speed-scale", type=speed_scale, default=1.0, help="play the trial this much slower than the envs (0, 1]")
    parser.add_argument("--home", action="store_true", help="enable and home the arms first (homing moves the joints; a dry run records it and takes them as homed)")
    parser.add_argument("--run-dir", type=Path, default=None, help="default: runs/dvrk-<UTC timestamp>")
    parser.add_argument("--perception", choices=("unet", "unet-gray"), default="unet", help="segmentation weights (default: the envs')")
    parser.add_argument("--rim-thickness-mm", type=float, default=None, help="rim bead thickness (default: the simulator's painted rim)")
    parser.add_argument("--seed", type=non_negative_int, default=0, help="seed of the RANSAC circle fit")
    add_ros_arguments(parser, default_version=None)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")

    from avsi_gym.dvrk.config import ConfigError, load_config, with_ros_arguments

    try:
        config = with_ros_arguments(load_config(args.config), args)
    except ConfigError as exc:
        print(f"avsi-dvrk run: {exc}", file=sys.stderr)
        return 2
    control_dt = args.speed_scale / config.rate_hz
    from avsi_gym.dvrk.runner import GripForceGauge, trial_context, trial_scene
    from avsi_gym.dvrk.tool_tracking import DvrkToolTracker
    from policies.loading import ResidualModelPolicy

    # What a dVRK gives a policy: the arms, the trial's shunt, the tick, the arms' measured_cf, the camera tool
    # tracker's measurements (both arms' calibration errors, the shunt in PSM2's jaw); no privileged sensor.
    tracker = DvrkToolTracker(trial_scene(config.shunt_od_m))
    tracker.warm_up()  # not in the trial's first tick
    context = trial_context(config.shunt_od_m, control_dt, grip_forces=GripForceGauge(), tool_tracker=tracker)
    policy = _load_policy(args, context)
    if policy is None:
        return 2
    # A residual (a trained or hand-written one) learned on the envs' steps; the controllers plan in seconds.
    if isinstance(policy, ResidualModelPolicy) and abs(control_dt - ENV_CONTROL_DT) > 1e-9:
        print(f"avsi-dvrk run: warning: the model was trained on {ENV_CONTROL_DT} s steps, this run ticks {control_dt:.4g} s "
              f"(rate_hz {config.rate_hz:g}, speed scale {args.speed_scale:g}): its residual is applied per tick", file=sys.stderr)  # fmt: skip
    return _run(args, config, context, policy)


def _load_policy(args, context):
    """The policy, its residual's spec read and checked against the sensors the context provides
    (``policies.loading``: a model observing a privileged sensor, or one a dVRK lacks, is refused, naming it)."""
    from policies.loading import PolicyLoadError, load_policy

    try:
        return load_policy(args.policy, context, experiment_config(args.experiment))
    except (FileNotFoundError, PolicyLoadError) as exc:
        print(f"avsi-dvrk run: {exc}", file=sys.stderr)
        return None


def _run(args, config, context, policy) -> int:
    from avsi_gym.dvrk.arm import ArmError
    from avsi_gym.dvrk.camera import CameraError, open_camera
    from avsi_gym.dvrk.check import connect, connect_arms
    from avsi_gym.dvrk.runner import RunLog, Runner
    from avsi_gym.dvrk.sim_bench import open_bench, verdict_line

    try:
        bus, clock = connect(config)
        arms = connect_arms(config, bus, clock)
    except ArmError as exc:
        print(f"avsi-dvrk run: {exc}", file=sys.stderr)
        return 1
    camera = bench = None
    try:
        bench = open_bench(bus, config.sim_namespace, config.connect_timeout_s)  # None on a robot
        camera = open_camera(config.camera.backend, config.camera.options, bus)
        log = RunLog(args.run_dir or RunLog.new_dir(), config.path)
        runner = Runner(
            config,
            arms,
            camera,
            _perception(args),
            policy,
            context,
            log,
            dry_run=args.dry_run,
            confirm=terminal_confirm if args.confirm_each else None,
            home=args.home,
            seed=args.seed,
            clock=clock.now,
            sleep=clock.sleep,
            bench=bench,
        )
        print(f"avsi-dvrk run: {_dry_run_note(args)}logging to {log.dir}", flush=True)
        summary = runner.run()
    except (ArmError, CameraError) as exc:
        print(f"avsi-dvrk run: {exc}", file=sys.stderr)
        return 1
    finally:
        if camera is not None:
            camera.close()
        for arm in arms.values():
            arm.close()
        if bench is not None:
            bench.close()
        clock.close()
    print(f"avsi-dvrk run: {summary['status']}: {summary['detail']} ({summary['ticks']} ticks, {summary['wall_time_s']:.1f} s)", flush=True)
    for r in summary["refusals"]:
        print(f"  refused: {r['arm']} {r['command']} by {r['rule']}: {r['detail']}")
    if summary.get("tick_timing"):
        from avsi_gym.dvrk.replay import tick_timing_line

        print(f"avsi-dvrk run: {tick_timing_line(summary['tick_timing'])}")
    if summary.get("tool_tracking"):
        from avsi_gym.dvrk.tool_tracking import tracking_line

        print(f"avsi-dvrk run: {tracking_line(summary['tool_tracking'])}")
    print(f"avsi-dvrk run: verdict: {verdict_line(summary, simulated=config.sim_namespace is not None)}")
    print(f"avsi-dvrk run: log: {log.dir} (log.jsonl, summary.json, frames/; 'avsi-dvrk replay {log.dir}' draws it)", flush=True)
    ok = summary["status"] == "completed" or (args.dry_run and summary["status"] == "time_limit")
    return 0 if ok else 1


def _dry_run_note(args: argparse.Namespace) -> str:
    """The start line's warning of what a dry run does not send."""
    if not args.dry_run:
        return ""
    homing = "--home is logged, not sent: the arms are taken as enabled and homed where they are; " if args.home else ""
    return f"DRY RUN, nothing is sent; {homing}"


def _perception(args):
    """The envs' pipeline (the shipped U-Net and the painted rim's thickness, unless overridden)."""
    from avsi_gym.perception.pipeline import load_rim_perception

    thickness = None if args.rim_thickness_mm is None else args.rim_thickness_mm * 1e-3
    return load_rim_perception(args.perception, rim_thickness=thickness)


if __name__ == "__main__":
    sys.exit(main())
