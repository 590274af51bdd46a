"""The paper's rim fit: RANSAC over 3-point circles, then a least-squares refinement.

Each of the 1,000 iterations samples three points, takes the circle through
them and counts the points within 1 mm of it (3D point-to-circle distance).
The best consensus is refined with :func:`fit_circle_lsq`, refitting to the
new inliers until they stop changing.

All candidates are evaluated at once with array operations. The inlier test
is a torus test, ``(|d|^2 - r^2 - t^2)^2 + 4 r^2 d_n^2 < 4 r^2 t^2`` for
``d = p - c``, ``d_n = d . n`` and threshold ``t``. For ``r >= t`` it is
exactly ``sqrt(d_n^2 + (|d - d_n n| - r)^2) < t`` (a circle smaller than the
threshold would also own points near its axis; the default radii are all
above 1 mm), but it needs no square root and is linear in per-point features,
so one product gives it for every (point, candidate) pair.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from avsi_gym.perception.circle import Circle, fit_circle_lsq

_CHUNK_ELEMENTS = 1 << 16
"""(point, candidate) pairs evaluated per block: small enough to stay in cache."""
_MAX_REFITS = 10
"""Refits converge in 2-5 on noisy half circles; this only bounds the loop."""
_REFIT_LOSS = 0.02
"""A refit that loses more than this fraction of the inliers is not taken."""
_MIN_SIN_ANGLE = 1e-3
"""Samples whose two sides are closer to parallel than this are collinear."""


@dataclass(frozen=True, eq=False)  # eq on arrays would be ambiguous
class RansacCircle:
    """Result of :func:`fit_circle_ransac`. ``reason`` says why when not ``found``."""

    found: bool
    circle: Circle | None
    n_points: int  # finite input points
    n_inliers: int
    inliers: np.ndarray  # (N_input,) bool, over all input points (non-finite ones False)
    reason: str  # "" when found


def point_circle_distance(points: np.ndarray, circle: Circle) -> np.ndarray:
    """3D distance from each point to the circle (not to its disc or plane)."""
    d = np.asarray(points, dtype=np.float64) - circle.centre
    d_n = d @ circle.normal
    d_r = np.linalg.norm(d - d_n[:, None] * circle.normal, axis=1) - circle.radius
    return np.hypot(d_n, d_r)


def fit_circle_ransac(
    points_world: np.ndarray,
    rng: np.random.Generator,
    *,
    inlier_threshold: float = 1e-3,
    iterations: int = 1000,
    radius_range: tuple[float, float] = (2e-3, 25e-3),
    min_inliers: int = 30,
    toward: np.ndarray | None = None,
) -> RansacCircle:
    """The circle that most points lie within ``inlier_threshold`` of.

    Never raises for unusable data (too few points, collinear points, no
    circle in ``radius_range`` with ``min_inliers`` support): it returns
    ``found=False`` with a reason. Raises ``ValueError`` only for an input that
    is not an (N, 3) array. Non-finite points are dropped. The normal points
    toward ``toward`` (e.g. the camera position) when given. Deterministic
    for a given ``rng`` state.
    """
    r_lo, r_hi = radius_range
    if not (0 < r_lo <= r_hi and inlier_threshold > 0 and iterations >= 1):
        raise ValueError(
            "need 0 < radius_range[0] <= radius_range[1], inlier_threshold > 0 and iterations >= 1, "
            f"got {radius_range}, {inlier_threshold}, {iterations}"
        )
    pts = _as_points(points_world)
    idx = np.flatnonzero(np.isfinite(pts).all(axis=1))
    p = pts[idx]
    n = len(p)
    need = max(3, int(min_inliers))
    if n < need:
        return _not_found(pts, n, f"rim not found: {n} points, need at least {need}")
    # Centring keeps the squared-distance expansion free of cancellation far from the origin.
    origin = p.mean(axis=0)
    q = p - origin
    centres, normals, radii = _sample_circles(q, rng, iterations, inlier_threshold, (r_lo, r_hi))
    if len(radii) == 0:
        radii_mm = f"{r_lo * 1e3:.1f}-{r_hi * 1e3:.1f} mm"
        reason = f"rim not found: none of {iterations} samples of {n} points gave a circle of {radii_mm}"
        return _not_found(pts, n, reason)
    counts = _count_inliers(q, centres, normals, radii, inlier_threshold)
    best = int(np.argmax(counts))
    if counts[best] < need:
        reason = f"rim not found: best circle has {int(counts[best])} inliers of {n} points, need at least {need}"
        return _not_found(pts, n, reason)
    seed = Circle(centres[best] + origin, normals[best], float(radii[best]))
    circle, inl = _refine(p, point_circle_distance(p, seed) < inlier_threshold, inlier_threshold, toward)
    return _result(pts, idx, n, circle, inl, need, (r_lo, r_hi))


def _as_points(points_world: np.ndarray) -> np.ndarray:
    pts = np.asarray(points_world, dtype=np.float64)
    if pts.size == 0:
        return np.empty((0, 3))
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points_world must be an (N, 3) array, got shape {pts.shape}")
    return pts


def _sample_circles(
    q: np.ndarray, rng: np.random.Generator, iterations: int, threshold: float, radius_range: tuple[float, float]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Circumcircles of ``iterations`` random point triples, degenerate ones dropped."""
    tri = q[rng.integers(0, len(q), size=(int(iterations), 3))]
    a = tri[:, 0]
    u, v = tri[:, 1] - a, tri[:, 2] - a
    w = np.cross(u, v)
    uu, vv, ww = (u * u).sum(1), (v * v).sum(1), (w * w).sum(1)
    side_min = np.minimum(np.minimum(uu, vv), ((v - u) ** 2).sum(1))
    # Points closer than the threshold pin nothing down at the scale RANSAC tests.
    ok = (side_min > threshold**2) & (ww > _MIN_SIN_ANGLE**2 * uu * vv)
    a, u, v, w, uu, vv, ww = a[ok], u[ok], v[ok], w[ok], uu[ok], vv[ok], ww[ok]
    offset = np.cross(uu[:, None] * v - vv[:, None] * u, w) / (2.0 * ww[:, None])
    radii = np.linalg.norm(offset, axis=1)
    keep = (radii >= radius_range[0]) & (radii <= radius_range[1])
    normals = w[keep] / np.sqrt(ww[keep])[:, None]
    return (a + offset)[keep], normals, radii[keep]


def _count_inliers(
    q: np.ndarray, centres: np.ndarray, normals: np.ndarray, radii: np.ndarray, threshold: float
) -> np.ndarray:
    """Inliers of every candidate, by the torus test of the module docstring.

    Scaled by ``1 / (2 r t)``, the test is ``A^2 + B^2 < 1`` with
    ``A = (|d|^2 - r^2 - t^2) / (2 r t)`` and ``B = d_n / t``, both dot
    products of the per-point features ``[q, |q|^2, 1]`` with per-candidate
    weights, so one float32 product gives both for a block of
    candidates. float32 is ample after centring: the test is relative to
    ``r t``, and the terms are at most a few (cm)^2.
    """
    t2 = threshold**2
    scale = 1.0 / (2.0 * radii * threshold)
    cc = (centres * centres).sum(1)
    cn = (centres * normals).sum(1)
    w_a = np.column_stack([-2.0 * centres, np.ones_like(radii), cc - radii**2 - t2]) * scale[:, None]
    w_b = np.column_stack([normals, np.zeros_like(radii), -cn]) / threshold
    w_a, w_b = w_a.astype(np.float32), w_b.astype(np.float32)
    feats_T = np.column_stack([q, (q * q).sum(1), np.ones(len(q))]).astype(np.float32).T.copy()
    counts = np.empty(len(radii), dtype=np.int64)
    step = max(1, _CHUNK_ELEMENTS // len(q))
    for s in range(0, len(radii), step):
        m = min(step, len(radii) - s)
        w = np.concatenate([w_a[s : s + m], w_b[s : s + m]])
        # einsum's own loop, not BLAS: a threaded GEMM this thin stalls 30x on a busy 2-core machine.
        AB = np.einsum("ck,kn->cn", w, feats_T, optimize=False)  # (2m, N): A rows, then B rows
        AB *= AB
        A2 = AB[:m]
        A2 += AB[m:]
        counts[s : s + m] = np.count_nonzero(A2 < 1.0, axis=1)
    return counts


def _refine(
    p: np.ndarray, inliers: np.ndarray, threshold: float, toward: np.ndarray | None
) -> tuple[Circle | None, np.ndarray]:
    """Least squares on the consensus, recount, refit while that changes the inliers.

    One refit is not enough: the consensus of a tilted 3-point seed cuts the
    noise of the true rim off on one side and takes in the stray points lying
    in its own (tilted) band, so its least-squares circle keeps part of the
    tilt (2-3 deg on a 3 mm half circle) at the same inlier count. Each refit
    shrinks that. Near the fixed point a few boundary points flip in and out,
    so an unchanged count is no stopping rule; a refit that loses more than
    ``_REFIT_LOSS`` of the inliers is a fit pulled away, and is not taken.
    """
    circle: Circle | None = None
    for _ in range(_MAX_REFITS):
        if inliers.sum() < 3:
            break
        candidate = fit_circle_lsq(p[inliers], toward=toward)
        new = point_circle_distance(p, candidate) < threshold
        if circle is not None and new.sum() < (1.0 - _REFIT_LOSS) * inliers.sum():
            break
        circle, inliers, unchanged = candidate, new, np.array_equal(new, inliers)
        if unchanged:
            break
    return circle, inliers


def _result(
    pts: np.ndarray,
    idx: np.ndarray,
    n: int,
    circle: Circle | None,
    inl: np.ndarray,
    need: int,
    radius_range: tuple[float, float],
) -> RansacCircle:
    mask = np.zeros(len(pts), dtype=bool)
    mask[idx[inl]] = True
    k = int(inl.sum())
    if circle is None or k < need:
        reason = f"rim not found: refined circle has {k} inliers of {n} points, need at least {need}"
        return RansacCircle(False, None, n, k, mask, reason)
    r_lo, r_hi = radius_range
    if not r_lo <= circle.radius <= r_hi:
        radii_mm = f"{r_lo * 1e3:.1f}-{r_hi * 1e3:.1f} mm"
        reason = f"rim not found: refined radius {circle.radius * 1e3:.2f} mm outside {radii_mm}"
        return RansacCircle(False, None, n, k, mask, reason)
    return RansacCircle(True, circle, n, k, mask, "")


def _not_found(pts: np.ndarray, n: int, reason: str) -> RansacCircle:
    return RansacCircle(False, None, n, 0, np.zeros(len(pts), dtype=bool), reason)
