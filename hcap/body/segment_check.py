"""Is a depth segment a person at all: checks of the segment alone, before any fit.

A flat sheet (a board, a door) is no body, and neither is a cluttered, hole-riddled surface
(shelves, a chair's frame).  Numpy only: the depth segmentation (which runs in its own worker
process) uses it without loading torch.  The pose's own confidence is :mod:`hcap.body.confidence`;
the thresholds of both are :class:`ConfidenceConfig` (figures: ``docs/decisions/pose_confidence.md``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class SegmentCheck:
    """What :func:`check_segment` found.  ``problems`` is empty for a plausible person."""

    planar_share: float          # share of the points within planar_tolerance_m of their best plane
    measured_share: float        # share of the silhouette's pixels with a depth reading
    problems: list[str] = field(default_factory=list)

    @property
    def is_person(self) -> bool:
        return not self.problems


@dataclass
class ConfidenceConfig:
    """Thresholds of the segment checks and the pose confidence (reasons beside each)."""

    # A point lies on the segment's plane within this: 2 cm, twice Kinect v1 noise at 1.5 m.
    planar_tolerance_m: float = 0.02
    # A body's front is curved (chest, arms, head): at most 65 % of its points lie within 2 cm of
    # one plane on the real frames (turntable, arms down), the board held in front 99 %.
    max_planar_share: float = 0.85
    # ... and its surface is whole: 78-99 % of a person's silhouette pixels have a reading on the
    # real frames; furniture picked as the person (a chair and shelves, RealSense) 63 %.
    min_measured_share: float = 0.70
    # Fewer than 9 % of a cluttered segment's points lie on one plane (the same furniture), a
    # person's at least 22 %.
    min_planar_share: float = 0.15
    # A depth point is explained when within this of the mesh (the tracker's re-seed distance).
    explained_m: float = 0.05
    # A frame's pose is flagged below this confidence (see pose_confidence).
    min_confidence: float = 0.6


def check_segment(points: np.ndarray, mask: np.ndarray, config: ConfidenceConfig | None = None) -> SegmentCheck:
    """Is the segment (its (N, 3) camera-space ``points`` and (H, W) bool silhouette ``mask``) a person?

    Two tests of the surface alone, measured before any model is fitted: a flat sheet
    (``planar_share`` above ``max_planar_share``: a board, a door) and a cluttered one
    (``planar_share`` below ``min_planar_share`` or few readings inside the silhouette: furniture).
    """
    cfg = config or ConfidenceConfig()
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must be (N, 3), got {pts.shape}")
    if len(pts) < 50:
        return SegmentCheck(0.0, 0.0, ["fewer than 50 depth points"])
    planar = planar_share(pts, cfg.planar_tolerance_m)
    measured = len(pts) / max(int(np.count_nonzero(mask)), 1)
    problems = []
    if planar > cfg.max_planar_share:
        problems.append(f"flat: {planar:.0%} of its points lie within {100 * cfg.planar_tolerance_m:.0f} cm of one "
                        f"plane (a board or a door, not a body; a body's front: at most 65 %)")
    if planar < cfg.min_planar_share or measured < cfg.min_measured_share:
        problems.append(f"cluttered: {planar:.0%} of its points on one plane, {measured:.0%} of its silhouette "
                        f"measured (furniture, not a body; a body: >= 22 % and >= 78 %)")
    return SegmentCheck(planar, measured, problems)


def planar_share(points: np.ndarray, tolerance_m: float, sample: int = 4000, rounds: int = 3) -> float:
    """Share of ``points`` (N, 3) within ``tolerance_m`` of their best plane: PCA, refitted on the
    60 % nearest points a few times (robust to arms and edges off the plane).

    >>> rng = np.random.default_rng(0)
    >>> sheet = np.c_[rng.uniform(-0.3, 0.3, (500, 2)), rng.normal(1.0, 0.003, 500)]
    >>> round(planar_share(sheet, 0.02), 2)
    1.0
    """
    p = np.asarray(points, dtype=np.float64)
    p = p[:: max(1, len(p) // sample)]
    c = np.median(p, axis=0)
    n = np.linalg.eigh(np.cov((p - c).T))[1][:, 0]
    for _ in range(rounds):
        r = np.abs((p - c) @ n)
        keep = r <= np.percentile(r, 60)
        c = p[keep].mean(axis=0)
        n = np.linalg.eigh(np.cov((p[keep] - c).T))[1][:, 0]
    return float(np.mean(np.abs((p - c) @ n) < tolerance_m))
