"""Scan and rig plausibility: a body cut by the frame says so; a full turn closes (the turntable)."""

from __future__ import annotations

import numpy as np
import pytest

import real_frames as rf
from hcap.body.model import SkinnedBody
from hcap.body.scan_rig import rig_scan


def test_rig_of_a_body_cut_at_the_knees_says_the_legs_were_not_seen():
    body = SkinnedBody.load("default")
    v = body.rest_vertices.numpy().astype(np.float64)
    f = body.faces.numpy()
    keep = v[:, 1] > 0.5                                    # nothing below the knees
    faces = f[keep[f].all(axis=1)]
    idx = np.flatnonzero(keep)
    remap = -np.ones(len(v), np.int64)
    remap[idx] = np.arange(len(idx))
    rigged = rig_scan(v[idx], remap[faces])
    rep = rigged.report
    assert rep["legs_seen"] is False
    assert any(n in rep["not_seen"] for n in ("LeftFoot", "RightFoot", "LeftToeBase"))
    assert any(w.startswith("the legs were not seen") for w in rep["warnings"]), rep["warnings"]
    assert "heading_margin_mm" in rep and np.isfinite(rep["heading_margin_mm"])
    # The whole body rigs without a warning about the legs, facing +Z.
    whole = rig_scan(v, f).report
    assert whole["legs_seen"] is True and not any("legs" in w for w in whole["warnings"])
    assert whole["heading_deg"] == 0.0 and whole["heading_margin_mm"] > 1.0


@pytest.mark.slow
def test_turntable_scan_closes_into_an_upper_body_and_the_rig_says_the_legs_were_not_seen(shared_data, tmp_path):
    from hcap.body.fusion import ScanConfig, scan_depth
    from hcap.body.scan_rig import read_scan_mesh

    files = rf.turntable_files(shared_data)
    folder = shared_data("real/person_turntable_kinect/frames")
    summary = scan_depth(folder, rf.turntable_camera(), tmp_path / "tt.ply", ScanConfig(), pattern="*_depth.png",
                         progress=False)
    assert summary["frames"] == len(files) and summary["back_seen"] and summary["turn_covered_deg"] > 330
    assert summary["watertight"]
    v, f = read_scan_mesh(tmp_path / "tt.ply")
    extent = np.ptp(v, axis=0)
    assert 0.4 < extent[1] < 1.0                           # an upper body and head, not a whole person
    assert extent[2] > 0.15                                # closed front to back, not a slab
    rep = rig_scan(v, f).report
    assert rep["legs_seen"] is False
