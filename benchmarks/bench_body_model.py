"""Benchmark of the body model and the synthetic depth renderer.

* LBS forward of the default body (3 500 vertices, 31 joints) at B = 1 and B = 8, and its autograd
  Jacobian d(vertices)/dq at B = 1 (what a Gauss-Newton tracker pays per iteration).  Peer in the same
  run: blending the 4x4 transforms by a plain matrix product ``W @ A.view(J, 16)`` (the smplx way),
  quoted as a ratio.
* ``render_depth`` at 320x240 (pose, rasterise, room, sensor model), and the rasteriser alone.

One core (torch.set_num_threads(1)); medians over repeats (ours and the peer timed alternately).

    python benchmarks/bench_body_model.py [--repeats 20]
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from hcap.body.lbs import axis_angle_to_matrix, forward_kinematics, split_pose  # noqa: E402
from hcap.body.model import SkinnedBody  # noqa: E402
from hcap.synthetic.depth import look_at, rasterize_depth, render_depth  # noqa: E402
from hcap.camera import Camera  # noqa: E402


def median_ms(fn, repeats: int, warmup: int = 3) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return 1000 * statistics.median(times)


def median_ms_pair(fa, fb, repeats: int, warmup: int = 3) -> tuple[float, float]:
    """Medians of two functions timed alternately, so load from other processes hits both alike."""
    for _ in range(warmup):
        fa(), fb()
    ta, tb = [], []
    for _ in range(repeats):
        t = time.perf_counter()
        fa()
        ta.append(time.perf_counter() - t)
        t = time.perf_counter()
        fb()
        tb.append(time.perf_counter() - t)
    return 1000 * statistics.median(ta), 1000 * statistics.median(tb)


def lbs_smplx_style(body: SkinnedBody, q: torch.Tensor) -> torch.Tensor:
    """Peer: SMPL's blend of flattened 4x4 transforms (T = W @ A), then homogeneous points."""
    t, aa = split_pose(q, body.num_joints)
    G = forward_kinematics(axis_angle_to_matrix(aa), body.rest_joints, body.parents, t)
    A = G.clone()
    A[..., :3, 3] = G[..., :3, 3] - (G[..., :3, :3] @ body.rest_joints[..., None]).squeeze(-1)
    T = (body.skin_weights @ A.reshape(q.shape[0], body.num_joints, 16)).reshape(q.shape[0], -1, 4, 4)
    vh = torch.cat([body.rest_vertices, torch.ones(body.num_vertices, 1)], 1)
    return (T @ vh[None, :, :, None])[..., :3, 0]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=20)
    args = ap.parse_args()
    torch.set_num_threads(1)
    body = SkinnedBody.load("default")
    g = torch.Generator().manual_seed(0)
    res: dict = {"machine": platform.platform(), "processor": platform.processor(), "threads": 1,
                 "vertices": body.num_vertices, "joints": body.num_joints}
    with torch.no_grad():
        for B in (1, 8):
            q = torch.randn(B, body.pose_dim, generator=g) * 0.3
            assert torch.allclose(body(q).vertices, lbs_smplx_style(body, q), atol=1e-5)
            ours, peer = median_ms_pair(lambda: body(q), lambda: lbs_smplx_style(body, q), args.repeats)
            res[f"lbs_forward_B{B}_ms"] = ours
            res[f"lbs_peer_smplx_style_B{B}_ms"] = peer
            res[f"lbs_peer_over_ours_B{B}"] = peer / ours
    q1 = torch.randn(1, body.pose_dim, generator=g) * 0.3
    jac = median_ms(lambda: torch.func.jacfwd(lambda x: body(x).vertices)(q1), max(3, args.repeats // 4), warmup=1)
    res["lbs_jacobian_jacfwd_B1_ms"] = jac
    cam = Camera.from_focal(262.5, (320, 240))
    M = look_at(np.array([0.0, 1.0, 3.0]), np.array([0.0, 0.9, 0.0]))
    qn = q1[0].numpy()
    res["render_depth_320x240_ms"] = median_ms(lambda: render_depth(body, qn, cam, M, rng=0), args.repeats)
    with torch.no_grad():
        v = body(q1).vertices[0].double().numpy() @ M[:3, :3].T + M[:3, 3]
    f = body.faces.numpy()
    res["rasterize_320x240_ms"] = median_ms(lambda: rasterize_depth(v, f, cam), args.repeats)
    out = ROOT / "benchmarks" / "results" / "bench_body_model.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=2) + "\n")
    for k, val in res.items():
        print(f"{k}: {val:.3f}" if isinstance(val, float) else f"{k}: {val}")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
