"""Record one trial as an MP4: ``avsi-eval video``.

Builds the cell's env with ``render_mode="rgb_array"``, rolls the policy through
one episode with ``eval.trial.run_episode`` and writes one frame per control step
(25 fps = the env's ``render_fps``, so the video plays in real time), overlaid with
the simulated time and the stage; the last frame is held for a while with the
verdict. ``--still`` also saves the first frame (without overlay) as a PNG.

The default seed is that of trial 0 of the cell in ``avsi-eval table1 --seed 0``;
``--trial-index I --base-seed S`` replays trial I of ``avsi-eval table1 --seed S``.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from eval.trial import EXPERIMENTS, Cell, env_options, make_env, make_policy, run_episode, trial_seed

HOLD_FINAL_S = 2.0
"""Seconds the last frame (with the verdict) is held at the end of the video."""
FAILURE_NAMES = {"D": "failure D (dilation)", "S": "failure S (shunt insertion)"}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="avsi-eval video",
        description="Record a video of one seeded trial of a Table I cell.",
    )
    parser.add_argument("--experiment", choices=EXPERIMENTS, default="dilation_screw",
                        help="Table I experiment (default: dilation_screw)")
    parser.add_argument("--vessel-angle-deg", type=float, default=0.0, help="vessel angle in degrees (default: 0)")
    parser.add_argument("--shunt-od-mm", type=float, default=14.0, help="shunt outer diameter in mm (default: 14)")
    parser.add_argument("--seed", type=int, default=None,
                        help="episode seed (default: the seed of trial 0 of the cell in 'avsi-eval table1 --seed 0')")
    parser.add_argument("--trial-index", type=int, default=None,
                        help="replay trial I of 'avsi-eval table1 --seed BASE_SEED' (not with --seed)")
    parser.add_argument("--base-seed", type=int, default=0, help="base seed of the table1 run for --trial-index (default: 0)")
    parser.add_argument("--policy", default="scripted", help="policy (default: scripted, the paper's controller; scripted-rim, a shipped name or a model .zip)")
    parser.add_argument("--width", type=int, default=640, help="frame width in pixels (default: 640)")
    parser.add_argument("--height", type=int, default=400, help="frame height in pixels (default: 400)")
    parser.add_argument("--fps", type=float, default=None,
                        help="video frame rate (default: the env's render_fps, 25 = real time)")
    parser.add_argument("--out", type=Path, default=Path("trial.mp4"), help="output MP4 (default: trial.mp4)")
    parser.add_argument("--still", type=Path, default=None, help="also save the first frame as this PNG")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    return parser


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.seed is not None and args.trial_index is not None:
        parser.error("give either --seed or --trial-index, not both")
    if args.trial_index is not None and args.trial_index < 0:
        parser.error(f"--trial-index must be >= 0, got {args.trial_index}")
    if args.width < 16 or args.height < 16:
        parser.error(f"--width and --height must be >= 16, got {args.width}x{args.height}")
    if args.fps is not None and args.fps <= 0:
        parser.error(f"--fps must be positive, got {args.fps}")
    if args.out.suffix.lower() != ".mp4":
        parser.error(f"--out must end in .mp4, got {str(args.out)!r}")
    if args.still is not None and args.still.suffix.lower() != ".png":
        parser.error(f"--still must end in .png, got {str(args.still)!r}")
    return args


def episode_seed(args: argparse.Namespace, cell: Cell) -> int:
    """``--seed`` as given, else the seed table1 gives trial ``--trial-index`` (default 0) of ``cell``."""
    if args.seed is not None:
        return args.seed
    return trial_seed(args.base_seed, cell, args.trial_index or 0)


def verdict(info: dict) -> str:
    if info.get("is_success"):
        return "SUCCESS"
    mode = info.get("failure_mode")
    text = FAILURE_NAMES.get(mode, f"failure {mode}") if mode else "failure"
    return text + (" - sim unstable" if info.get("sim_unstable") else "")


def put_lines(frame: np.ndarray, lines: Sequence[str], color: tuple[int, int, int] = (255, 255, 255)) -> np.ndarray:
    """Draw ``lines`` top-left on an RGB frame (in place) over a translucent dark box, sized to the frame."""
    import cv2

    h = frame.shape[0]
    scale = max(0.3, 0.55 * h / 400)
    thick = max(1, round(h / 400))
    font = cv2.FONT_HERSHEY_SIMPLEX
    (_, text_h), _ = cv2.getTextSize("Ag", font, scale, thick)
    step = int(text_h * 1.8)
    pad = max(3, text_h // 2)
    width = max(cv2.getTextSize(t, font, scale, thick)[0][0] for t in lines)
    x1, y1 = min(frame.shape[1], 2 * pad + width), min(h, pad + step * len(lines))
    frame[:y1, :x1] = (frame[:y1, :x1] * 0.45).astype(frame.dtype)
    for i, text in enumerate(lines):
        cv2.putText(frame, text, (pad, step * (i + 1) - step // 4), font, scale, color, thick, cv2.LINE_AA)
    return frame


def phase_name(policy) -> str | None:
    """The scripted policy's current phase, where it exposes one."""
    sequencers = getattr(policy, "_sequencers", None)
    if not sequencers or sequencers[0] is None:
        return None
    try:
        return str(sequencers[0].phase_name)
    except (AttributeError, IndexError):
        return None


class Recorder:
    """Writes the frames of one episode to an MP4 (RGB in, BGR to OpenCV)."""

    def __init__(self, path: Path, fps: float, width: int, height: int, still: Path | None, progress: bool) -> None:
        import cv2
        from tqdm import tqdm

        path.parent.mkdir(parents=True, exist_ok=True)
        self.writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (width, height))
        if not self.writer.isOpened():
            raise RuntimeError(f"OpenCV could not open {path} for writing with the mp4v codec")
        self.size = (width, height)
        self.still = still
        self.frames = 0
        self.last: np.ndarray | None = None
        self.bar = tqdm(unit="step", desc="recording", disable=not progress, file=sys.stderr)

    def write(self, rgb: np.ndarray, lines: Sequence[str], color: tuple[int, int, int] = (255, 255, 255)) -> None:
        import cv2

        rgb = np.ascontiguousarray(rgb, dtype=np.uint8)
        if (rgb.shape[1], rgb.shape[0]) != self.size:
            raise RuntimeError(f"rendered frame is {rgb.shape[1]}x{rgb.shape[0]}, expected {self.size[0]}x{self.size[1]}")
        if self.frames == 0 and self.still is not None:
            self.still.parent.mkdir(parents=True, exist_ok=True)
            if not cv2.imwrite(str(self.still), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
                raise RuntimeError(f"could not write {self.still}")
        self.last = rgb.copy()
        frame = put_lines(rgb.copy(), lines, color)
        self.writer.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
        self.frames += 1

    def close(self) -> None:
        self.writer.release()
        self.bar.close()


def record(args: argparse.Namespace, cell: Cell, seed: int) -> tuple[dict, int]:
    """Roll one episode, writing a frame per control step; returns the final info and the frame count."""
    env = make_env(cell, render_mode="rgb_array", width=args.width, height=args.height, **env_options(args.policy))
    try:
        fps = args.fps or float(env.metadata.get("render_fps", 25))
        policy = make_policy(args.policy, env, cell.experiment)
        rec = Recorder(args.out, fps, args.width, args.height, args.still, not args.no_progress)
        try:
            def on_step(e) -> None:
                u = e.unwrapped
                phase = phase_name(policy)
                stage = u.stage + (f" / {phase}" if phase else "")
                rec.write(e.render(), [f"{cell.key}  seed {seed}", f"t = {u.sim.time - u.t_start:5.2f} s", stage])
                rec.bar.update()

            info, _ = run_episode(env, policy, seed, on_step=on_step)
            if rec.last is not None:
                color = (80, 255, 80) if info["is_success"] else (255, 90, 90)
                lines = [cell.key + f"  seed {seed}", f"t = {info['trial_time_s']:5.2f} s", verdict(info)]
                for _ in range(max(1, round(HOLD_FINAL_S * fps))):
                    rec.write(rec.last, lines, color)
        finally:
            rec.close()
    finally:
        env.close()
    return info, rec.frames


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    cell = Cell(args.experiment, args.vessel_angle_deg, args.shunt_od_mm)
    seed = episode_seed(args, cell)
    info, frames = record(args, cell, seed)
    still = f" still={args.still}" if args.still else ""
    print(f"{cell.key} seed={seed}: success={bool(info['is_success'])} failure_mode={info['failure_mode']} "
          f"trial_time_s={info['trial_time_s']:.2f} frames={frames} out={args.out}{still}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
