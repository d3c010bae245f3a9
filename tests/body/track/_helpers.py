"""Helpers of the body-tracking tests: a small rendered clip with a fast config, output and segment comparisons."""

from __future__ import annotations

import numpy as np

from hcap.synthetic.depth import SynthConfig, synthesize

# Held out from the shipped prior (scripts/build_pose_prior.py: HELD_OUT).
HELD_OUT_3DSMAX = "mocap/cmu_3dsmax/bvh11_131_03.bvh"


def _same_segment(a, b):
    if a is None or b is None:
        return a is b
    return (all(np.array_equal(getattr(a, k), getattr(b, k), equal_nan=True)
                for k in ("mask", "points", "pixels", "normals", "contour", "head_center", "up", "depth_m"))
            and (a.floor is None) == (b.floor is None)
            and (a.floor is None or np.array_equal(a.floor.normal, b.floor.normal) and a.floor.offset == b.floor.offset))


def _small_clip(tmp_path, shared_data, frames=6, size=(160, 120)):
    bvh = shared_data(HELD_OUT_3DSMAX)
    d = tmp_path / "clip"
    synthesize(bvh, d, frames=frames, config=SynthConfig(size=size))
    cfg = tmp_path / "fast.toml"
    cfg.write_text("first_iterations = 12\n")
    return d, cfg


def _same_outputs(out_a, out_b):
    """Two runs' outputs agree bit for bit: joints and every array of pose.npz."""
    assert np.array_equal(np.load(out_a / "joints.npy"), np.load(out_b / "joints.npy"))
    with np.load(out_a / "pose.npz") as a, np.load(out_b / "pose.npz") as b:
        assert set(a.files) == set(b.files)
        for k in a.files:
            assert np.array_equal(a[k], b[k], equal_nan=a[k].dtype.kind == "f"), k
