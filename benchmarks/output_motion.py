"""What the exported motion of a demo capture does against its truth: the first frames, the floor.

    hcap demo --out DEMO && python benchmarks/output_motion.py DEMO

Prints (JSON): the hands' movement over the first frames of ``capture.bvh`` (cm a frame, the truth's
beside it), the BVH root at frame 0 and its OFFSET, the lowest vertex of the fit before the floor
contact and of the exported poses after, and the MPJPE against the truth (world frame) of the frames
the floor contact changed, before and after it, and of the whole take.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from hcap.body.bvh import read_bvh
from hcap.body.lbs import pose_in_camera
from hcap.body.model import SkinnedBody
from hcap.io.arrays import read_npz


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("demo", type=Path)
    args = ap.parse_args()
    body = SkinnedBody.load("default")
    p = read_npz(args.demo / "capture" / "params.npz", "a capture's parameters")
    t = read_npz(args.demo / "session" / "truth.npz", "a simulated session's truth")
    W = p["world_from_camera"]
    root = body.rest_joints[0].double().numpy()

    def joints(q):
        with torch.no_grad():
            return body(torch.from_numpy(q).float()).joints.double().numpy()

    def lowest(q):
        with torch.no_grad():
            return body(torch.from_numpy(q).float()).vertices[..., 1].amin(1).double().numpy()

    J_true = joints(pose_in_camera(t["q_depth"], root, W))
    q_fit = pose_in_camera(p["q_depth"], root, W)      # the fit, in the world, before the floor contact
    J_fit, J_out = joints(q_fit), joints(p["q_world"])
    bvh = read_bvh(args.demo / "capture" / "capture.bvh")
    P = bvh.global_positions() / 100.0
    hands = [body.joint_index(n) for n in ("LeftHand", "RightHand")]
    step = lambda X: np.round(np.linalg.norm(np.diff(X[:6, hands], axis=0), axis=2) * 100, 1).tolist()  # noqa: E731
    changed = np.abs(p["q_world"] - q_fit).max(1) > 1e-9
    err = lambda J: np.linalg.norm(J - J_true, axis=2).mean(1) * 1000  # noqa: E731
    e_fit, e_out = err(J_fit), err(J_out)
    print(json.dumps({
        "bvh_root_offset": bvh.offsets[0].tolist(), "bvh_root_frame0_m": np.round(P[0, 0], 4).tolist(),
        "hands_cm_a_frame_first_5": step(P), "truth_hands_cm_a_frame_first_5": step(J_true),
        "frames_changed_by_floor_contact": int(changed.sum()),
        "lowest_vertex_before_mm": float(lowest(q_fit).min() * 1000), "lowest_vertex_after_mm": float(lowest(p["q_world"]).min() * 1000),
        "mpjpe_changed_frames_mm": [float(e_fit[changed].mean()), float(e_out[changed].mean())] if changed.any() else None,
        "mpjpe_all_frames_mm": [float(e_fit.mean()), float(e_out.mean())],
    }, indent=1))


if __name__ == "__main__":
    main()
