"""How far to believe a body pose: checks of the segment and a per-frame confidence of the fit.

A fit can look fine by its own measures and still be wrong: a board held in front of the body is
segmented as the person and the model crumples inside it with every depth point explained; two
touching people become one segment and the model straddles them; furniture is picked as the
nearest "person".  These pure functions give the evidence that such frames are not right:

- :func:`hcap.body.segment_check.check_segment` looks at the segment alone: a flat sheet (a board, a door) is no body,
  and neither is a cluttered, hole-riddled surface (shelves, a chair's frame).
- :func:`model_silhouette` rasterises the posed mesh into the depth image, and
  :func:`pose_confidence` compares it with the person's silhouette and depth: how much of the
  person the model covers, how much of the model lies where there is no person (model without
  data: the model sticks out of the person, or straddles two), and how much of the person's depth
  is farther than a few centimetres from the mesh (data without model).

Figures behind the thresholds were measured on the real frames in ``../shared/data`` (five Kinect v1
people, two RealSense D415 frames, twelve Kinect v1 arm poses, the turntable person): see
``docs/decisions/pose_confidence.md``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
import torch

from hcap.body.segment_check import ConfidenceConfig, SegmentCheck


def model_silhouette(vertices: np.ndarray, faces: np.ndarray, camera, shape: tuple[int, int]) -> np.ndarray:
    """(H, W) bool: the pixels the mesh (vertices (V, 3) in camera space, faces (F, 3)) covers in
    ``camera``'s image of ``shape`` (H, W).  Faces behind the camera are left out."""

    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    front = np.all(v[f][..., 2] > 0.05, axis=1)
    uv = camera.project(v)
    tri = np.round(uv[f[front]] * 4).astype(np.int32)       # 2 bits of sub-pixel precision
    h, w = shape
    lim = 4 * max(h, w) * 4
    tri = tri[np.all(np.abs(tri) < lim, axis=(1, 2))]        # far outside the image: no pixel of it
    out = np.zeros(shape, np.uint8)
    # One triangle at a time: fillPoly over many overlapping polygons fills by the even-odd rule.
    for t in tri:
        cv2.fillConvexPoly(out, t, 1, lineType=cv2.LINE_8, shift=2)
    return out.astype(bool)


@dataclass
class PoseConfidence:
    """The evidence for one frame's pose (all shares in [0, 1]) and the confidence made of it."""

    coverage: float       # share of the person's silhouette the model covers
    overreach: float      # share of the model's silhouette (where the sensor read something) off the person
    unexplained: float    # share of the person's depth points farther than explained_m from the mesh
    confidence: float     # (1 - unexplained) * (1 - overreach) * min(1, coverage / 0.8)
    problems: list[str] = field(default_factory=list)

    @property
    def flagged(self) -> bool:
        return bool(self.problems)


def pose_confidence(model_mask: np.ndarray, person_mask: np.ndarray, depth_m: np.ndarray, unexplained: float,
                    segment: SegmentCheck | None = None, config: ConfidenceConfig | None = None) -> PoseConfidence:
    """Confidence of a pose from its model silhouette (``model_mask``, :func:`model_silhouette`),
    the person's silhouette and the frame's depth (metres, 0 = no reading), the tracker's share of
    unexplained depth points, and the segment's check.

    Model pixels without a reading are left out of ``overreach`` (the sensor saw nothing there: out
    of range, a shadow, the rows a Kinect leaves blank), and so are model pixels outside the image
    (legs below the frame are not the model's fault).  Coverage counts for up to 0.8: a silhouette
    includes the bridged holes and hair that no model covers.
    """
    cfg = config or ConfidenceConfig()
    model = np.asarray(model_mask, bool)
    person = np.asarray(person_mask, bool)
    if model.shape != person.shape or depth_m.shape != person.shape:
        raise ValueError(f"masks and depth must have one shape, got {model.shape}, {person.shape}, {depth_m.shape}")
    seen = model & (depth_m > 0)
    n_person = max(int(np.count_nonzero(person)), 1)
    coverage = float(np.count_nonzero(model & person)) / n_person
    overreach = float(np.count_nonzero(seen & ~person)) / max(int(np.count_nonzero(seen)), 1)
    un = float(unexplained) if np.isfinite(unexplained) else 1.0
    conf = (1.0 - un) * (1.0 - overreach) * min(1.0, coverage / 0.8)
    problems = list(segment.problems) if segment is not None else []
    if conf < cfg.min_confidence:
        problems.append(f"confidence {conf:.2f} < {cfg.min_confidence:g}: the model covers {coverage:.0%} of the "
                        f"person, {overreach:.0%} of it lies off the person, {un:.0%} of the depth is unexplained")
    return PoseConfidence(coverage, overreach, un, float(conf), problems)


def pose_confidences(tracker, segments, poses: np.ndarray, config: ConfidenceConfig | None = None,
                     seed: int = 0) -> list[PoseConfidence | None]:
    """:func:`pose_confidence` of each reported pose ``poses`` (F, D) against its frame's segment
    (``segments``: F :class:`~hcap.body.depth.PersonSegment` or None; None gives None), with the
    tracker's body, camera and unexplained-depth measure (its points drawn with ``seed``: the same
    frames give the same figures)."""

    body = tracker.body
    faces = body.faces.numpy() if hasattr(body.faces, "numpy") else np.asarray(body.faces)
    rng = np.random.default_rng(seed)
    out: list[PoseConfidence | None] = []
    for seg, q in zip(segments, np.asarray(poses, dtype=np.float64)):
        if seg is None or not np.all(np.isfinite(q)):
            out.append(None)
            continue
        with torch.no_grad():
            verts = body.forward(torch.from_numpy(q[None]).to(body.rest_vertices.dtype)).vertices[0].numpy()
        model = model_silhouette(verts, faces, tracker.camera, seg.mask.shape)
        frame = tracker.frame_data(seg, rng=rng)
        un = float(tracker.unexplained_points(frame, q).mean())
        check = SegmentCheck(0.0, 0.0, list(seg.problems))
        out.append(pose_confidence(model, seg.mask, seg.depth_m, un, check, config))
    return out
