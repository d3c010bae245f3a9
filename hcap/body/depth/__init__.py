"""Depth frames: uint16 depth -> the person's points, normals, silhouette, contour and head centre.

The pipeline for one frame (each step a plain function; :func:`segment_person` composes them):

1. :func:`depth_to_metres` checks the raw frame (uint16 units, size of the intrinsics, not empty)
   and scales it to metres;
2. :func:`backproject_depth` lifts every pixel to camera space with the depth camera's intrinsics;
3. :func:`fit_floor_plane` finds the floor by RANSAC among near-horizontal planes (the camera is
   assumed roughly upright, within ``floor_max_tilt_deg``);
4. foreground = readings in the depth range and off the floor;
5. :func:`depth_components` splits the foreground at depth discontinuities into connected parts;
   the person is the nearest (or the largest) part of plausible human size, with its fragments
   (:func:`attach_fragments`) and, when tracking, the parts that lie where it was in the previous
   frame at its depth then (:func:`join_previous`);
6. :func:`depth_normals` from cross products of neighbouring points, :func:`silhouette_contour`,
   and :func:`head_center` (the top of the person's segment), which gives the face fit's
   translation prior through :func:`face_translation_prior` (``T_g = M⁻¹ · P_depth``).

A take's frames in order, as a tracker reads them: :func:`segment_take` (each frame cut with the
previous frame's segment, the floor held once found) and :class:`SegmentWorker` (the same in a
worker process, ahead of the caller: one core fits while the other segments).

Conventions: camera space is OpenCV's (x right, y down, z forward, metres); pixels are (x, y), 0-based.

Example:
    >>> import numpy as np
    >>> from hcap.camera import Camera
    >>> cam = Camera.from_focal(50.0, (64, 48))
    >>> raw = np.zeros((48, 64), np.uint16); raw[:] = 4000      # a wall 4 m away
    >>> raw[4:44, 28:36] = 2000                                  # a 1.6 m x 0.32 m "person" at 2 m
    >>> seg = segment_person(raw, cam, DepthConfig(floor=False))
    >>> int(seg.mask.sum()), round(seg.height_m, 2), round(float(seg.points[:, 2].mean()), 2)
    (320, 1.56, 2.0)
"""


from hcap.body.depth.components import attach_fragments, depth_components
from hcap.body.depth.features import depth_normals, face_translation_prior, head_center, silhouette_contour
from hcap.body.depth.segment import (CAMERA_UP, DepthConfig, FloorPlane, NoPersonError, PersonSegment,
                                     PreviousPerson, backproject_depth, depth_to_metres, fit_floor_plane,
                                     join_previous, overlay_image, segment_person)
from hcap.body.depth.take import (FacingHints, SegmentWorker, TakeFrame, previous_person, saved_silhouette_problem,
                                  segment_take)

__all__ = ["attach_fragments", "depth_components", "depth_normals", "face_translation_prior", "head_center",
           "silhouette_contour", "CAMERA_UP", "DepthConfig", "FloorPlane", "NoPersonError", "PersonSegment",
           "backproject_depth", "depth_to_metres", "fit_floor_plane", "join_previous", "overlay_image",
           "segment_person", "PreviousPerson", "FacingHints", "SegmentWorker", "TakeFrame", "previous_person",
           "saved_silhouette_problem", "segment_take"]
