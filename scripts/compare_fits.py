"""Are the face fit's, the face tracker's and the scan rig's results bit-identical between two revisions?

For refactors of the shared solvers (``hcap.optim.lm``, ``hcap.so3``): each revision, in a temporary
git worktree, fits the same problems with its own code and saves every result array; the arrays are
compared bit for bit.  The problems: 4 single frames of the default face model (known parameters,
0.5 px landmark noise, a depth prior 2 mm off), 12 tracked frames (:meth:`FaceTracker.track`: the
held-identity fast path), and the scan rig (``fit_body_to_scan``) on the default body posed and
scaled by 3 %.

    python scripts/compare_fits.py a19974f HEAD          # exit 0: identical, 1: they differ
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]

# Run in the revision's own interpreter state (only APIs both sides have).
FITS = r'''
import sys
import numpy as np
import torch
from hcap.body.model import SkinnedBody
from hcap.body.scan_rig import RigConfig, fit_body_to_scan
from hcap.camera import Camera
from hcap.face.fitting import FaceTracker, FitConfig, fit, rodrigues
from hcap.face.model import BilinearFaceModel

out = {}
m = BilinearFaceModel.load("default")
cam = Camera.from_focal(3000.0, (1920, 1080))
nb = len(m.expression_names)
for s in range(4):
    g = torch.Generator().manual_seed(s)
    w_id = m.id_mean + torch.linalg.cholesky(m.id_cov.double()).float() @ torch.randn(m.n_id, generator=g)
    c = torch.zeros(nb + 1)
    c[torch.randperm(nb, generator=g)[:3] + 1] = torch.rand(3, generator=g) * 0.5
    c[0] = 1 - c[1:].sum()
    w_exp = m.expression_factor.T @ c
    r = torch.randn(3, generator=g) * 0.15
    T = torch.tensor([0.03, -0.02, 1.2]) + torch.randn(3, generator=g) * 0.02
    P = (m.landmarks(w_id, w_exp)[0] @ rodrigues(r).T + T).double().numpy()
    uv = cam.project(P) + np.random.default_rng(s).normal(0, 0.5, (68, 2))
    f = fit(uv, m, cam, T.double().numpy() + 0.002, None)
    for k in ("rotation", "translation", "w_id", "w_exp", "landmarks_3d"):
        out[f"face{s}_{k}"] = np.asarray(getattr(f, k))
g = torch.Generator().manual_seed(7)
w_id = m.id_mean + torch.linalg.cholesky(m.id_cov.double()).float() @ torch.randn(m.n_id, generator=g)
lms, priors = [], []
for k in range(12):
    c = torch.zeros(nb + 1)
    c[(k % nb) + 1], c[0] = 0.4, 0.6
    r = torch.tensor([0.05 * np.sin(k / 3), 0.2 * np.sin(k / 4), 0.0], dtype=torch.float32)
    T = torch.tensor([0.03, -0.02, 1.2])
    P = (m.landmarks(w_id, m.expression_factor.T @ c)[0] @ rodrigues(r).T + T).double().numpy()
    lms.append(cam.project(P) + np.random.default_rng(k).normal(0, 0.5, (68, 2)))
    priors.append(T.double().numpy())
for i, f in enumerate(FaceTracker(m, cam, FitConfig()).track(lms, priors)):
    for k in ("rotation", "translation", "w_exp", "landmarks_3d"):
        out[f"track{i}_{k}"] = np.asarray(getattr(f, k))
body = SkinnedBody.load("default")
q = torch.zeros(body.pose_dim)
q[3 + 3 * body.joint_index("LeftArm") + 2] = 0.4
posed = body(q[None])
V = posed.vertices[0].double()
tri = V[body.faces]
fn = torch.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0], dim=-1)
N = torch.zeros_like(V).index_add_(0, body.faces.reshape(-1), fn.repeat_interleave(3, 0))
N = (N / N.norm(dim=-1, keepdim=True).clamp_min(1e-12)).numpy()
V = V.numpy() * 1.03
V[:, 1] -= V[:, 1].min()
rig = fit_body_to_scan(V, N, body, RigConfig(iterations=8, heading_iterations=4), seed=0)
out["rig_theta"], out["rig_q"], out["rig_mean_distance_m"] = rig.theta.numpy(), rig.q, np.array(rig.mean_distance_m)
np.savez(sys.argv[1], **out)
'''


def _run(cmd: list[str], cwd: Path, env: dict | None = None) -> None:
    done = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True)
    if done.returncode != 0:
        sys.exit(f"{' '.join(cmd[:3])} ... (in {cwd}) failed:\n{done.stderr[-2000:]}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("rev_a")
    ap.add_argument("rev_b")
    args = ap.parse_args()
    results = {}
    with tempfile.TemporaryDirectory(prefix="hcap-fits-") as tmp_name:
        tmp = Path(tmp_name)
        for rev in (args.rev_a, args.rev_b):
            sha = subprocess.run(["git", "rev-parse", "--short", rev], cwd=REPO, capture_output=True, text=True,
                                 check=True).stdout.strip()
            wt = tmp / f"wt_{sha}"
            _run(["git", "worktree", "add", "--detach", str(wt), rev], REPO)
            try:
                print(f"{sha}: fitting ...", flush=True)
                _run([sys.executable, "-c", FITS, str(tmp / f"{sha}.npz")], wt, {**os.environ, "PYTHONPATH": str(wt)})
            finally:
                _run(["git", "worktree", "remove", "--force", str(wt)], REPO)
            with np.load(tmp / f"{sha}.npz") as z:
                results[sha] = {k: z[k] for k in z.files}
    (sa, a), (sb, b) = results.items()
    differ = sorted(k for k in set(a) | set(b)
                    if k not in a or k not in b or a[k].dtype != b[k].dtype or a[k].tobytes() != b[k].tobytes())
    print(f"{sa} vs {sb}: {len(set(a) | set(b))} arrays (4 face fits, 12 tracked frames, the scan rig), "
          + ("all identical" if not differ else f"{len(differ)} differ: {', '.join(differ)}"))
    print("VERDICT: " + ("bit-identical results" if not differ else "the results DIFFER"))
    return 0 if not differ else 1


if __name__ == "__main__":
    sys.exit(main())
