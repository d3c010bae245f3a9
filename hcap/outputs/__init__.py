"""What a capture writes (docs/outputs.md): ``expressions.csv`` (Live Link Face, :mod:`.livelink`),
``capture.bvh``, ``capture.glb`` (:mod:`.gltf`, the avatar of :mod:`.avatar`), ``report.html``
(:mod:`.report`, with the 3D view of :mod:`.viewer`), the overlays (:mod:`.render`,
:mod:`.capture_files`); where the character stands: :mod:`.placement`.  All writes are atomic."""

from hcap.body.bvh import write_bvh
from hcap.body.retarget import body_motion_to_bvh
from hcap.outputs.avatar import FaceMorphs, build_avatar, face_morphs
from hcap.outputs.gltf import posed_vertices_from_glb, write_glb
from hcap.outputs.livelink import (HEADER, LIVE_LINK_BLENDSHAPES, live_link_timecode, read_expressions_csv, timecode_seconds,
                                   write_expressions_csv)
from hcap.outputs.report import truth_from_simulation, write_report

__all__ = ["FaceMorphs", "build_avatar", "face_morphs", "posed_vertices_from_glb", "write_glb", "HEADER", "LIVE_LINK_BLENDSHAPES",
           "live_link_timecode", "timecode_seconds", "read_expressions_csv", "write_expressions_csv", "truth_from_simulation", "write_report",
           "write_capture_bvh"]


def write_capture_bvh(path, body, q_world, fps: float) -> None:
    """``capture.bvh``: the body's poses (Y-up world frame) on the body's own rig, centimetres,
    through the body engineer's writer (:func:`hcap.body.retarget.body_motion_to_bvh`)."""
    write_bvh(path, body_motion_to_bvh(body, q_world, fps))
