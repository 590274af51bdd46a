"""``avsi-eval perception``: rim estimation accuracy on held-out renders, with overlays.

    avsi-eval perception --data data/val [--model unet|unet-gray|PATH] [--masks network|luv|gt]
                         [--overlays 16] [--out results/perception] [--json]

For every sample: segment (or take the LUV / ground-truth mask), deproject
through the sample's noisy depth, RANSAC-fit the circle, and compare with the
true rim (the least-squares circle through the rim ring's vertices, written by
the generator). Reports median / 90th-percentile centre error (mm), normal
error (deg), radius error (mm) and how often the rim was not found; writes
``perception.json`` and overlay images (mask in red, fitted circle in green,
true circle in blue) for a person to look at.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from avsi_gym.perception.circle import Circle, fit_circle_lsq
from avsi_gym.perception.datagen import read_sample, sample_folders
from avsi_gym.perception.dataset import resolve_split
from avsi_gym.perception.deproject import project
from avsi_gym.perception.frames import RGBDFrame
from avsi_gym.perception.pipeline import PipelineResult, RimPerception
from avsi_gym.perception.render import PAINTED_RIM_THICKNESS
from avsi_gym.perception.segmenter import load_segmenter

TARGETS = {"centre_mm": 0.5, "normal_deg": 3.0, "radius_mm": 0.3}
"""Median errors the issue asks for on held-out renders."""


def true_circle(meta: dict) -> Circle:
    T = np.asarray(meta["T_world_cam"])
    return fit_circle_lsq(np.asarray(meta["rim_points_world"]), toward=T[:3, 3])


def circle_errors(fit: Circle, truth: Circle) -> dict[str, float]:
    cos = float(np.clip(abs(fit.normal @ truth.normal), -1.0, 1.0))
    return {
        "centre_mm": 1e3 * float(np.linalg.norm(fit.centre - truth.centre)),
        "normal_deg": float(np.degrees(np.arccos(cos))),
        "radius_mm": 1e3 * abs(fit.radius - truth.radius),
    }


def _circle_pixels(circle: Circle, frame: RGBDFrame, n: int = 120) -> np.ndarray:
    a = np.abs(circle.normal)
    helper = np.eye(3)[int(np.argmin(a))]
    e1 = np.cross(circle.normal, helper)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(circle.normal, e1)
    t = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    p = circle.centre + circle.radius * (np.cos(t)[:, None] * e1 + np.sin(t)[:, None] * e2)
    uv, _ = project(p, frame.K, frame.T_world_cam)
    return np.round(uv).astype(np.int32)


def overlay(result: PipelineResult, truth: Circle) -> np.ndarray:
    """RGB with the mask (red), the true circle (blue) and the fitted circle (green)."""
    img = result.frame.rgb.copy()
    img[result.mask] = (0.5 * img[result.mask] + [127, 0, 0]).astype(np.uint8)
    cv2.polylines(img, [_circle_pixels(truth, result.frame)], True, (60, 60, 255), 1, cv2.LINE_AA)
    if result.estimate.found:
        cv2.polylines(img, [_circle_pixels(result.estimate.circle, result.frame)], True, (0, 255, 0), 1, cv2.LINE_AA)
    return img


def summarise(errors: list[dict[str, float]], n_samples: int) -> dict:
    out: dict = {"samples": n_samples, "found": len(errors), "not_found": n_samples - len(errors)}
    for key, target in TARGETS.items():
        values = np.array([e[key] for e in errors]) if errors else np.array([np.nan])
        out[key] = {
            "median": float(np.median(values)),
            "p90": float(np.percentile(values, 90)),
            "mean": float(np.mean(values)),
            "target_median": target,
            "meets_target": bool(np.median(values) <= target),
        }
    return out


def evaluate(data: Path, model: str, masks: str, overlays: int, out: Path | None, progress: bool = True) -> dict:
    folders = sample_folders(resolve_split(data)[1])
    if not folders:
        raise FileNotFoundError(f"no complete samples in {resolve_split(data)[1]} (make them with 'avsi-data generate')")
    pipeline = RimPerception(load_segmenter(model) if masks == "network" else None, rim_thickness=PAINTED_RIM_THICKNESS)
    if out is not None:
        (out / "overlays").mkdir(parents=True, exist_ok=True)
    errors, per_sample = [], []
    for k, folder in enumerate(tqdm(folders, disable=not progress, desc="perception")):
        s = read_sample(folder)
        meta = s["meta"]
        frame = RGBDFrame(s["rgb"], s["depth"], np.asarray(meta["K"]), np.asarray(meta["T_world_cam"]))
        rng = np.random.default_rng(k)
        mask = None if masks == "network" else s["mask" if masks == "luv" else "gt"]
        result = pipeline.run(frame, np.asarray(meta["fixed_points_world"]), rng, mask=mask)
        truth = true_circle(meta)
        row = {"sample": folder.name, "found": result.estimate.found, "reason": result.reason, "points": result.n_points}
        if result.estimate.found:
            row.update(circle_errors(result.estimate.circle, truth))
            errors.append({key: row[key] for key in TARGETS})
        per_sample.append(row)
        if out is not None and k < overlays:
            cv2.imwrite(str(out / "overlays" / f"{folder.name}.png"), cv2.cvtColor(overlay(result, truth), cv2.COLOR_RGB2BGR))
    report = {"data": str(data), "model": model, "masks": masks, **summarise(errors, len(folders)), "per_sample": per_sample}
    if out is not None:
        (out / "perception.json").write_text(json.dumps(report, indent=2))
    return report


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="avsi-eval perception", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, required=True, help="a split folder (data/val) or a dataset root")
    parser.add_argument("--model", default="unet", help="unet, unet-gray or a model file (default unet)")
    parser.add_argument("--masks", choices=("network", "luv", "gt"), default="network",
                        help="segment with the network, or take the LUV / ground-truth masks (geometry alone)")  # fmt: skip
    parser.add_argument("--overlays", type=int, default=16, help="overlay images to write (default 16)")
    parser.add_argument("--out", type=Path, default=None, help="folder for perception.json and overlays/")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")
    parser.add_argument("--no-progress", action="store_true")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(sys.argv[1:] if argv is None else argv)
    try:
        report = evaluate(args.data, args.model, args.masks, args.overlays, args.out, progress=not args.no_progress)
    except (FileNotFoundError, ValueError) as exc:
        print(f"avsi-eval perception: error: {exc}", file=sys.stderr)
        return 1
    summary = {k: v for k, v in report.items() if k != "per_sample"}
    if args.json:
        print(json.dumps(summary, indent=2))
        return 0
    print(f"{summary['samples']} samples, rim found in {summary['found']} ({args.masks} masks, model {args.model})")
    for key in TARGETS:
        s = summary[key]
        flag = "ok" if s["meets_target"] else "MISSES"
        print(f"  {key:<11} median {s['median']:.3f}  p90 {s['p90']:.3f}  mean {s['mean']:.3f}  (target <= {s['target_median']}: {flag})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
