"""The stages before the per-frame passes: the clock map (flash sync) and the rig (calibration)."""

from __future__ import annotations

import logging
from pathlib import Path

from hcap.calib import calibrate_rig
from hcap.camera import Camera, Rig
from hcap.capture.streams import KnownClock
from hcap.capture.timing import StageTimer
from hcap.sync import synchronize

log = logging.getLogger(__name__)


def sync_stage(session, face_src, kinect_color_src, out: Path, timer: StageTimer):
    """The clock map: from ``session.toml`` when given there, else by the flashes seen in both
    streams (``OUT/sync.json``; its plot ``sync.png`` is drawn with the other outputs, after the
    passes, so matplotlib is not held in memory beside the depth worker).  Returns (clock,
    SyncResult or None)."""
    if session.sync_offset_s is not None:
        log.info("sync: known clock map from session.toml (offset %.4f s, rate %.6f)", session.sync_offset_s, session.sync_rate)
        return KnownClock(session.sync_offset_s, session.sync_rate), None
    with timer("sync"):
        res = synchronize(face_src, kinect_color_src)
    res.save(out / "sync.json")
    log.info("sync: t_kinect = %.6f t_face %+.4f s (%d flashes matched)", res.rate, res.offset_s, len(res.matched))
    return res, res


def rig_stage(session, out: Path, timer: StageTimer) -> tuple[Rig, dict]:
    """The rig: a ready ``rig.json`` from the session, else Zhang's calibration on its chessboard
    pairs (``OUT/rig.json``).  Returns the rig and the calibration's figures for the summary."""
    if session.rig is not None:
        return Rig.load(session.rig), {"source": str(session.rig)}
    depth_cam = Camera.load(session.depth_intrinsics) if session.depth_intrinsics else None
    with timer("calibration"):
        res = calibrate_rig(session.calib_color, session.calib_depth, session.board, session.square_m,
                            depth_camera=depth_cam, color_source=str(session.calib_color[0].parent),
                            depth_source=str(session.calib_depth[0].parent))
    res.rig.save(out / "rig.json")
    return res.rig, {"baseline_mm": res.stereo.baseline_m * 1000.0, "stereo_rms_px": res.rig.stereo_rms_px,
                     "views": len(res.views), "dropped": list(res.dropped)}
