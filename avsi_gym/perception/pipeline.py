"""The paper's rim state estimation from camera frames.

    RGB + depth + K + T_world_cam
      -> region of interest around the vessel (the network's scale)
      -> rim segmentation (asymmetric U-Net)
      -> deprojection of the mask through the depth image -> rim points, world frame
      -> surface-to-centreline correction (the camera sees the rim's surface)
      -> RANSAC circle (3-point samples, 1 mm inliers, 1,000 iterations) + least squares
      -> grasp plan (equidistant from the two fixed points)

It accepts any frames, simulated or real (:class:`RGBDFrame` validates them);
the hardware wrapper feeds it a real camera's. A rim that is not found gives an
estimate with ``found=False`` and a reason, never an exception.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from avsi_gym.perception.circle import Circle, fit_circle_lsq
from avsi_gym.perception.deproject import cam_to_world, deproject
from avsi_gym.perception.frames import RGBDFrame, crop_to_roi
from avsi_gym.perception.grasp import GraspPlan, plan_grasp
from avsi_gym.perception.oracle import RimEstimate
from avsi_gym.perception.ransac import fit_circle_ransac, point_circle_distance
from avsi_gym.perception.segmenter import Segmenter

RIM_THICKNESS = 1.5e-3
"""The paper's rim thickness; the camera sees the near half of it."""
REFINE_BAND = 5e-3
"""Final least squares over the points within this distance of the RANSAC circle.
The paper's 1 mm consensus holds only part of the rim: the bead is 1.5-2 mm
thick and a rim held at two points is out of round by up to +-2 mm (measured in
the simulator), so a circle through the best 1 mm consensus can tilt by 10-30
deg. Refitting on the whole bead, still rejecting instruments and clutter
further away, took the 90th-percentile normal error on ground-truth masks from
19 deg to 4.7 deg (median 2.5 -> 1.9 deg; centre 1.1 -> 0.35 mm)."""
REFINE_ROUNDS = 4


def not_found_estimate(fixed_points: np.ndarray) -> RimEstimate:
    """An all-zero (finite) estimate flagged as not found."""
    zero = np.zeros(3)
    return RimEstimate(False, Circle(zero, np.array([0.0, 0.0, 1.0]), 0.0), GraspPlan(zero, np.eye(3), zero), fixed_points)


@dataclass(frozen=True)
class PipelineResult:
    """The estimate and what a person debugging it wants to see."""

    estimate: RimEstimate
    mask: np.ndarray  # (H, W) bool, in the frame the network saw
    frame: RGBDFrame  # that frame (the region of interest when cropped)
    n_points: int
    n_inliers: int
    reason: str
    timings_s: dict[str, float] = field(default_factory=dict)


class RimPerception:
    """Segmentation network + deprojection + RANSAC + grasp plan."""

    def __init__(
        self,
        segmenter: Segmenter | None,
        *,
        rim_thickness: float = RIM_THICKNESS,
        inlier_threshold: float = 1e-3,
        iterations: int = 1000,
        min_points: int = 30,
        refine_band: float = REFINE_BAND,
    ) -> None:
        self.segmenter = segmenter
        # A tube seen from one side: pixels spread evenly across its projected
        # width lie on average (pi/4) * its radius nearer than its centreline.
        self.surface_offset = 0.25 * math.pi * 0.5 * rim_thickness
        self.inlier_threshold = inlier_threshold
        self.iterations = iterations
        self.min_points = min_points
        self.refine_band = refine_band

    def refine(self, points: np.ndarray, circle: Circle, toward: np.ndarray) -> Circle:
        """Least squares over the whole rim bead around the consensus circle."""
        for _ in range(REFINE_ROUNDS):
            near = point_circle_distance(points, circle) < self.refine_band
            if near.sum() < self.min_points:
                break
            circle = fit_circle_lsq(points[near], toward=toward)
        return circle

    def region_of_interest(self, frame: RGBDFrame, p_world_roi: np.ndarray | None) -> RGBDFrame:
        """The window the network was trained on, around ``p_world_roi`` (e.g. the holders' midpoint)."""
        size = None if self.segmenter is None else self.segmenter.roi_size_m
        if p_world_roi is None or size is None:
            return frame
        return crop_to_roi(frame, p_world_roi, size, self.segmenter.width)

    def rim_points(self, frame: RGBDFrame, mask: np.ndarray) -> np.ndarray:
        """World points of the rim's centreline under the masked pixels."""
        p_cam = deproject(mask, frame.depth, frame.K)
        ranges = np.linalg.norm(p_cam, axis=1, keepdims=True)
        p_cam = p_cam + self.surface_offset * p_cam / np.maximum(ranges, 1e-9)
        return cam_to_world(p_cam, frame.T_world_cam)

    def run(
        self,
        frame: RGBDFrame,
        fixed_points_world: np.ndarray,
        rng: np.random.Generator,
        p_world_roi: np.ndarray | None = None,
        mask: np.ndarray | None = None,
    ) -> PipelineResult:
        """Estimate the rim in ``frame``; ``mask`` (in the region of interest) skips the network,
        e.g. to measure the geometry alone on ground-truth masks."""
        fixed = np.asarray(fixed_points_world, dtype=float)
        timings: dict[str, float] = {}
        t0 = time.perf_counter()
        roi = self.region_of_interest(frame, p_world_roi)
        if mask is None:
            mask = self.segmenter.predict(roi.rgb)
        elif mask.shape != roi.shape:
            raise ValueError(f"mask shape {mask.shape} does not match the frame's {roi.shape}")
        t1 = time.perf_counter()
        points = self.rim_points(roi, mask)
        t2 = time.perf_counter()
        fit = fit_circle_ransac(
            points,
            rng,
            inlier_threshold=self.inlier_threshold,
            iterations=self.iterations,
            min_inliers=self.min_points,
            toward=roi.T_world_cam[:3, 3],
        )
        if fit.found:
            circle = self.refine(points, fit.circle, roi.T_world_cam[:3, 3])
        t3 = time.perf_counter()
        timings.update(segmentation=t1 - t0, deprojection=t2 - t1, ransac=t3 - t2, total=t3 - t0)
        if not fit.found:
            return PipelineResult(not_found_estimate(fixed), mask, roi, fit.n_points, fit.n_inliers, fit.reason, timings)
        estimate = RimEstimate(True, circle, plan_grasp(circle, fixed), fixed)
        return PipelineResult(estimate, mask, roi, fit.n_points, fit.n_inliers, "", timings)


def load_rim_perception(mode: str = "unet", rim_thickness: float | None = None) -> RimPerception:
    """The envs' learned pipeline: the shipped weights of ``mode`` (``"unet"`` RGB or
    ``"unet-gray"``, see ``segmenter.load_segmenter``) and the painted rim band's
    thickness (``render.PAINTED_RIM_THICKNESS`` unless ``rim_thickness``, m, is given:
    a real phantom's painted bead may differ)."""
    from avsi_gym.perception.render import PAINTED_RIM_THICKNESS  # MuJoCo rendering: only when used
    from avsi_gym.perception.segmenter import load_segmenter

    thickness = PAINTED_RIM_THICKNESS if rim_thickness is None else rim_thickness
    return RimPerception(load_segmenter(mode), rim_thickness=thickness)

