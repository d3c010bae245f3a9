"""Per-frame fit of the bilinear face model to 68 2D landmarks, with the depth translation prior.

The energy (an ``nn.Module``, :class:`FaceFitEnergy`) is the method's

    E = Σ_k ‖Π(R·X_k(w_id, w_exp) + T) − p_k‖²  +  λ_t ‖T − T_g‖²  +  λ_id ‖w_id − μ_id‖²_Σid⁻¹  +  λ_exp ‖w_exp − μ_exp‖²_Σexp⁻¹

with Π the colour camera's pinhole (no skew, no distortion: the landmarks are undistorted first).

Normalisation (the λ are relative to the pixel² residual, as in the method): reprojection residuals
are in pixels, summed over the 68 points; the translation prior is measured in millimetres
(``translation_prior_unit_m``), so λ_t = 1 makes 1 mm of depth disagreement cost as much as 1 px² of
reprojection — the scale at which a depth camera's translation (a few mm of noise) should win over
the nearly unobservable depth of a long-focus view; in metres λ_t = 1 would be 10⁶ times weaker and
do nothing.  The Mahalanobis terms are in units of the training set's standard deviations.

Solvers are small functions composed in one loop (eos style): :func:`levenberg_marquardt` runs any
block given its residual and Jacobian; :func:`solve_pose`, :func:`solve_identity`,
:func:`solve_expression` make those for the blocks; :func:`fit_frames` does block coordinate descent
(R, T) | w_id | w_exp over ``rounds`` rounds (w_id jointly over all given frames).  Jacobians come
from autograd (``torch.func.jacfwd``, the reference) or closed form (``jacobian="analytic"``, the
default because it is ~10x faster; a test checks the two agree).

Tracking with the identity held (:class:`hcap.face.tracker.FaceTracker`) runs the same (R, T) block
and the blendshape solver of :mod:`hcap.face.expressions` (or the method's w_exp block) warm-started
frame to frame.

Example:
    >>> import numpy as np, torch
    >>> from hcap.camera import Camera
    >>> from hcap.face.model import BilinearFaceModel
    >>> m = BilinearFaceModel.load("default")
    >>> cam = Camera.from_focal(2000.0, (1280, 960))
    >>> T = torch.tensor([0.01, -0.02, 1.0])
    >>> pts = cam.project((m.landmarks(m.id_mean, m.exp_mean)[0] + T).double().numpy())
    >>> res = fit(pts, m, cam, translation_prior=T.numpy())
    >>> res.rmse_px < 0.05, bool(np.allclose(res.translation, T.numpy(), atol=1e-3))
    (True, True)
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import cv2
import numpy as np
import torch
from torch import Tensor, nn

from hcap.camera import Camera
from hcap.errors import InputError
from hcap.face.expressions import BlendshapeBasis, BlendshapeSolver, ExpressionConfig, fit_blendshapes, observable_channels
from hcap.face.model import N_LANDMARKS, BilinearFaceModel
from hcap.io.arrays import read_npy
from hcap.optim.lm import Linearization, levenberg_marquardt
from hcap.so3 import rodrigues, rodrigues_fast, rotation_to_axis_angle

_EYE3 = torch.eye(3)

log = logging.getLogger(__name__)


@dataclass
class FitConfig:
    """Weights and solver settings of the face fit (``configs/face_fit.toml`` overrides them)."""

    # The method's weights, relative to the pixel² reprojection sum (see the module docstring).
    lambda_translation: float = 1.0
    lambda_id: float = 1e-3
    lambda_exp: float = 1e-3
    # The translation prior's residual is (T - T_g) / this: millimetres, so λ_t has an effect.
    translation_prior_unit_m: float = 1e-3
    # Weight of the prior across the view (its x, y in the colour camera) relative to along it (z).
    # The depth camera is there for the distance, which a long-focus view barely sees; across the
    # view the landmarks place a 300 px face better than the depth head centre (3-4 mm of wander),
    # and an isotropic prior (1, the method's) turns that into head rotation.  Face rotation error on
    # hcap demo with 1 / 0.1 / 0.01: 3.3 / 2.0 / 1.8 degrees from the true landmarks (+1 px), 4.5 /
    # 4.3 / 5.9 from the detector's (whose correlated errors the depth prior then holds back).
    # Tracked frames and a sequence's keyframes; a single image keeps the isotropic prior, with which
    # its 10 cold-start rounds converge (with a weak lateral prior an off-centre face needed ~30).
    translation_prior_lateral: float = 0.1
    # The reprojection term is the mean over the 68 landmarks of the squared pixel error ("mean"), or
    # the method's plain sum ("sum").  With the sum, λ_id = λ_exp = 0.001 are ~250x weaker than the
    # Bayes weight for 0.5 px noise (σ² = 0.25 per Mahalanobis unit) and the shape's depth drifts
    # freely (recovery test: 3-5 mm of 3D error, BCD still not converged after 100 rounds); the mean
    # makes the same λ's 68x stronger relative to the data and independent of the point count.
    reprojection: str = "mean"
    # Block coordinate descent rounds over (R, T) | w_id | w_exp when warm-started (tracking): the method's 3.
    rounds: int = 3
    # Rounds from a cold start (first frame, keyframes, single images).  From the mean face, BCD
    # zig-zags along the size/depth valley (the pose block trades T_z for the wrong face size, the
    # identity block then fits the size to that T_z): measured on the recovery test, 3 rounds leave
    # 1-20 mm of z error with the depth prior, 10 rounds under 1.1 mm.
    cold_start_rounds: int = 10
    # LM iterations per block per round from a cold start: the blocks are small and nearly quadratic.
    iterations: int = 5
    # When tracking, the previous frame's solution is within a pixel or two: one LM step per block
    # per round suffices.
    tracking_iterations: int = 1
    # Initial LM damping μ in (JᵀJ + μ·diag(JᵀJ)); adapted x10 / ÷10 on rejection / acceptance.
    damping: float = 1e-3
    # Keyframes for the identity in FaceTracker.fit (evenly spread over the sequence).
    n_keyframes: int = 5
    # The offline stage (FaceTracker.smooth) re-fits the identity over all the take's tracked frames
    # (their poses and expressions held) before refining them, this many times (0: the keyframes' identity).
    # On hcap demo with the detector's landmarks 0 / 1 / 2 / 3 give an expression MAE of 0.055 / 0.050 /
    # 0.047 / 0.046 and a mesh error of 11.5 / 11.0 / 10.7 / 10.4 mm; each costs one more offline pass.
    offline_identity_rounds: int = 2
    # "analytic" (closed-form Jacobians, fast) or "autograd" (torch.func.jacfwd, the reference).
    jacobian: str = "analytic"
    # Tracked frames' expressions: "blendshapes" (hcap.face.expressions: weights in [0, 1], sparse,
    # smooth in time, robust to bad landmarks, unobservable channels held at 0) or "gaussian" (the
    # method's w_exp under λ_exp's Gaussian prior, unbounded: on the demo its 46 channels that are 0
    # in the truth averaged 0.23).  Needs a model with named blendshapes; others fall back to "gaussian".
    expressions: str = "blendshapes"
    expression: ExpressionConfig = field(default_factory=ExpressionConfig)

    def __post_init__(self) -> None:
        if self.reprojection not in ("mean", "sum"):
            raise ValueError(f"reprojection must be 'mean' or 'sum', got {self.reprojection!r}")
        if self.jacobian not in ("analytic", "autograd"):
            raise ValueError(f"jacobian must be 'analytic' or 'autograd', got {self.jacobian!r}")
        if self.expressions not in ("blendshapes", "gaussian"):
            raise ValueError(f"expressions must be 'blendshapes' or 'gaussian', got {self.expressions!r}")
        if min(self.lambda_translation, self.lambda_id, self.lambda_exp, self.translation_prior_lateral) < 0:
            raise ValueError("the λ weights must be non-negative")
        if min(self.rounds, self.cold_start_rounds, self.iterations, self.tracking_iterations) < 1 \
                or self.offline_identity_rounds < 0:
            raise ValueError("rounds and iterations must be at least 1 (offline_identity_rounds at least 0)")


@dataclass
class FaceFit:
    """One frame's fit: pose (axis-angle, metres), weights, blendshape weights and reprojection error."""

    rotation: np.ndarray          # (3,) axis-angle, model -> colour camera
    translation: np.ndarray       # (3,) metres, colour camera space
    w_id: np.ndarray
    w_exp: np.ndarray
    blendshapes: dict[str, float] | None
    rmse_px: float                # root mean square of the 68 point distances
    landmarks_3d: np.ndarray      # (68, 3) fitted landmarks in camera space, metres
    source: str = ""

    def to_dict(self) -> dict:
        d = {"source": self.source, "R": self.rotation.tolist(), "T": self.translation.tolist(),
             "w_id": self.w_id.tolist(), "w_exp": self.w_exp.tolist(), "rmse_px": float(self.rmse_px)}
        d["blendshapes"] = self.blendshapes
        return d


# -- geometry ----------------------------------------------------------------------------------
def project(points: Tensor, K: Tensor) -> Tensor:
    """Pinhole projection (N, 3) -> (N, 2) with K (3, 3)."""
    return points[:, :2] / points[:, 2:3] * K.diagonal()[:2] + K[:2, 2]


# -- the energy --------------------------------------------------------------------------------
class FaceFitEnergy(nn.Module):
    """The fitting energy of one frame as a module; the model and camera are buffers, nothing is optimised here.

    ``forward(R, T, w_id, w_exp, landmarks, translation_prior)`` returns the scalar energy (R a (3, 3)
    matrix or a (3,) axis-angle); :meth:`residuals` the stacked residual vector whose squared norm it is.
    The block solvers use the same terms (:meth:`reprojection` and the priors).  ``tracking``: the
    energy of a sequence (its keyframes and tracked frames), whose translation prior weighs
    ``translation_prior_lateral`` across the view (a single image's keeps it isotropic).
    """

    def __init__(self, model: BilinearFaceModel, K: Tensor, config: FitConfig, tracking: bool = False):
        super().__init__()
        self.model = model
        self.register_buffer("K", torch.as_tensor(K, dtype=torch.float32).reshape(3, 3))
        self.register_buffer("f2", self.K.diagonal()[:2].clone())
        self.register_buffer("c2", self.K[:2, 2].clone())
        self.config = config
        # Weight of each pixel residual: 1/sqrt(68) makes ‖r‖² the mean squared error over the points.
        self.rw = 1.0 / math.sqrt(N_LANDMARKS) if config.reprojection == "mean" else 1.0
        self.register_buffer("f2w", self.f2 * self.rw)
        self.sqrt_lt = math.sqrt(config.lambda_translation) / config.translation_prior_unit_m
        # Per-axis square roots of the prior's weights (x, y across the view, z along it).
        lat = math.sqrt(config.translation_prior_lateral) if tracking else 1.0
        self.register_buffer("prior_axes", torch.tensor([lat, lat, 1.0]))
        self.sqrt_lid = math.sqrt(config.lambda_id)
        self.sqrt_lexp = math.sqrt(config.lambda_exp)
        # Normal-equation form of the Mahalanobis priors: λ Σ⁻¹ (their JᵀJ) for the analytic solvers.
        self.register_buffer("id_precision", config.lambda_id * (model.id_prior_sqrt @ model.id_prior_sqrt.T))
        self.register_buffer("exp_precision", config.lambda_exp * (model.exp_prior_sqrt @ model.exp_prior_sqrt.T))

    def reprojection(self, R: Tensor, T: Tensor, points: Tensor, landmarks: Tensor) -> Tensor:
        """(136,) weighted pixel residuals (x ``rw``) of model points (68, 3) seen with pose R, T."""
        C = points @ R.T + T
        return ((C[:, :2] / C[:, 2:3] * self.f2 + self.c2 - landmarks) * self.rw).reshape(-1)

    def translation_prior(self, T: Tensor, translation_prior: Tensor | None) -> Tensor:
        if translation_prior is None or self.config.lambda_translation == 0:
            return T.new_zeros(0)
        return self.sqrt_lt * self.prior_axes * (T - translation_prior)

    def id_prior(self, w_id: Tensor) -> Tensor:
        return self.sqrt_lid * ((w_id - self.model.id_mean) @ self.model.id_prior_sqrt)

    def exp_prior(self, w_exp: Tensor) -> Tensor:
        return self.sqrt_lexp * ((w_exp - self.model.exp_mean) @ self.model.exp_prior_sqrt)

    def residuals(self, R: Tensor, T: Tensor, w_id: Tensor, w_exp: Tensor, landmarks: Tensor,
                  translation_prior: Tensor | None = None) -> Tensor:
        if R.shape == (3,):
            R = rodrigues(R)
        pts = self.model.landmarks(w_id, w_exp)[0]
        return torch.cat([self.reprojection(R, T, pts, landmarks), self.translation_prior(T, translation_prior),
                          self.id_prior(w_id), self.exp_prior(w_exp)])

    def forward(self, R: Tensor, T: Tensor, w_id: Tensor, w_exp: Tensor, landmarks: Tensor,
                translation_prior: Tensor | None = None) -> Tensor:
        r = self.residuals(R, T, w_id, w_exp, landmarks, translation_prior)
        return r @ r


# -- the generic LM step -----------------------------------------------------------------------
def autograd_linearization(residual: Callable, retract: Callable, x, n: int) -> Linearization:
    """The reference: J = d residual(retract(x, s)) / d s at s = 0 by ``torch.func.jacfwd``."""
    zero = torch.zeros(n, dtype=torch.float32)
    J = torch.func.jacfwd(lambda s: residual(retract(x, s)))(zero)
    r = residual(x)
    return Linearization(J.T @ J, J.T @ r, r @ r)


def _add(x: Tensor, s: Tensor) -> Tensor:
    return x + s


def _retract_pose(x, s):
    return rodrigues(s[:3]) @ x[0], x[1] + s[3:]


def _retract_pose_fast(x, s):
    return rodrigues_fast(s[:3]) @ x[0], x[1] + s[3:]


# -- the three blocks --------------------------------------------------------------------------
def pose_block(energy: FaceFitEnergy, points: Tensor, landmarks: Tensor, translation_prior: Tensor | None):
    """(linearize, cost, retract) of the (R, T) block with the model points (68, 3) held; x = (R, T)."""
    use_prior = translation_prior is not None and energy.config.lambda_translation > 0
    lt = energy.sqrt_lt ** 2
    a2 = energy.prior_axes ** 2

    def residual(x):
        return torch.cat([energy.reprojection(x[0], x[1], points, landmarks), energy.translation_prior(x[1], translation_prior)])

    def cost(x):
        r = energy.reprojection(x[0], x[1], points, landmarks)
        c = r @ r
        if use_prior:
            d = x[1] - translation_prior
            c = c + lt * (d @ (a2 * d))
        return c

    if energy.config.jacobian == "autograd":
        return (lambda x: autograd_linearization(residual, _retract_pose, x, 6)), cost, _retract_pose

    lm_flat = landmarks.reshape(-1)
    rw = energy.rw
    if use_prior:
        J_prior = torch.cat([torch.zeros(3, 3), energy.sqrt_lt * torch.diag(energy.prior_axes)], dim=1)  # d prior / d (δ, t)

    def linearize(x):
        R, T = x
        rp = points @ R.T
        C = rp + T
        iz = 1.0 / C[:, 2:3]
        xy = C[:, :2] * iz
        r = (torch.addcmul(energy.c2, xy, energy.f2).view(-1) - lm_flat) * rw
        fi = energy.f2w * iz
        Dp = torch.cat([torch.diag_embed(fi), (-fi * xy)[:, :, None]], dim=2)      # rw · d project / d C, (68, 2, 3)
        # d C / d δ = -[R p]×, and a row a of Dp gives aᵀ(-[rp]×) = (rp × a)ᵀ.
        J = torch.cat([torch.linalg.cross(rp[:, None, :].expand(-1, 2, -1), Dp), Dp], dim=2).view(-1, 6)
        if use_prior:
            J = torch.cat([J, J_prior])
            r = torch.cat([r, energy.translation_prior(T, translation_prior)])
        Jt = J.T
        return Linearization(Jt @ J, Jt @ r, r @ r)

    return linearize, cost, _retract_pose_fast


def weight_block(energy: FaceFitEnergy, frames: Sequence[tuple[Tensor, Tensor, Tensor, Tensor]], prior: str):
    """(linearize, cost, retract) of a weight block: landmarks linear in w in every frame,
    ``frames`` = [(basis (204, n), R, T, landmarks)], ``prior`` "id" or "exp"."""
    m = energy.model
    mean = m.id_mean if prior == "id" else m.exp_mean
    precision = energy.id_precision if prior == "id" else energy.exp_precision
    prior_res = energy.id_prior if prior == "id" else energy.exp_prior

    def cost(x):
        c = sum(((r := energy.reprojection(R, T, (B @ x).view(N_LANDMARKS, 3), lm)) @ r for B, R, T, lm in frames))
        d = x - mean
        return c + d @ (precision @ d)

    if energy.config.jacobian == "autograd":
        def residual(x):
            return torch.cat([energy.reprojection(R, T, (B @ x).view(N_LANDMARKS, 3), lm) for B, R, T, lm in frames]
                             + [prior_res(x)])
        n = frames[0][0].shape[1]
        return (lambda x: autograd_linearization(residual, _add, x, n)), cost, _add

    B3s = [B.view(N_LANDMARKS, 3, -1) for B, _, _, _ in frames]

    def linearize(x):
        d = x - mean
        Pd = precision @ d
        A, g, c = precision, Pd, d @ Pd
        for (B, R, T, lm), B3 in zip(frames, B3s):
            C = (B @ x).view(N_LANDMARKS, 3) @ R.T + T
            iz = 1.0 / C[:, 2:3]
            xy = C[:, :2] * iz
            r = (torch.addcmul(energy.c2, xy, energy.f2) - lm).view(-1) * energy.rw
            # rw · d project / d C · R in one go: row i is rw·f_i/z · (R_i − xy_i · R_2), (68, 2, 3).
            DpR = (R[:2] - xy[:, :, None] * R[2]) * (energy.f2w * iz)[:, :, None]
            J = torch.matmul(DpR, B3).view(2 * N_LANDMARKS, -1)                      # d C / d w = R · B
            Jt = J.T
            A, g, c = A + Jt @ J, g + Jt @ r, c + r @ r
        return Linearization(A, g, c)

    return linearize, cost, _add


def solve_pose(energy: FaceFitEnergy, R: Tensor, T: Tensor, points: Tensor, landmarks: Tensor,
               translation_prior: Tensor | None, iterations: int) -> tuple[Tensor, Tensor]:
    """(R, T) with the model points (68, 3) held: 6 unknowns, rotation updated as exp(δ)·R."""
    lin, cost, retract = pose_block(energy, points, landmarks, translation_prior)
    (R, T), _ = levenberg_marquardt(lin, cost, (R, T), retract, iterations, energy.config.damping)
    return R, T


def solve_identity(energy: FaceFitEnergy, frames: Sequence[tuple[Tensor, Tensor, Tensor, Tensor]], w_id: Tensor,
                   iterations: int) -> Tensor:
    """w_id jointly over frames [(R, T, w_exp, landmarks)]: one identity, each frame its own pose and expression."""
    m = energy.model
    lin, cost, retract = weight_block(energy, [(m.landmark_id_basis(we), R, T, lm) for R, T, we, lm in frames], "id")
    return levenberg_marquardt(lin, cost, w_id, retract, iterations, energy.config.damping)[0]


def solve_expression(energy: FaceFitEnergy, R: Tensor, T: Tensor, exp_basis: Tensor, w_exp: Tensor,
                     landmarks: Tensor, iterations: int) -> Tensor:
    """w_exp of one frame with the identity held (``exp_basis`` = model.landmark_exp_basis(w_id), (204, n_exp))."""
    lin, cost, retract = weight_block(energy, [(exp_basis, R, T, landmarks)], "exp")
    return levenberg_marquardt(lin, cost, w_exp, retract, iterations, energy.config.damping)[0]


def initial_translation(points: Tensor, landmarks: Tensor, K: Tensor) -> Tensor:
    """Closed-form T with R = 0 and no depth: u·(Z + Tz) = fx·(X + Tx) + cx·(Z + Tz) is linear in T."""
    P, uv = points.double(), landmarks.double()
    Kd = K.double()
    fx, fy, cx, cy = Kd[0, 0], Kd[1, 1], Kd[0, 2], Kd[1, 2]
    du, dv = uv[:, 0] - cx, uv[:, 1] - cy
    n = P.shape[0]
    A = torch.zeros(2 * n, 3, dtype=torch.float64)
    b = torch.zeros(2 * n, dtype=torch.float64)
    A[:n, 0], A[:n, 2], b[:n] = fx, -du, du * P[:, 2] - fx * P[:, 0]
    A[n:, 1], A[n:, 2], b[n:] = fy, -dv, dv * P[:, 2] - fy * P[:, 1]
    T = torch.linalg.lstsq(A, b[:, None]).solution[:, 0]
    return T.float()


# -- inputs ------------------------------------------------------------------------------------
def check_landmarks(points, source: str = "landmarks") -> np.ndarray:
    """Validate a (68, 2) pixel array: finite and not collapsed; raises InputError naming ``source``."""
    p = np.asarray(points, dtype=np.float64)
    if p.shape != (N_LANDMARKS, 2):
        raise InputError(source, f"need {N_LANDMARKS} landmarks of (x, y), got an array of shape {list(p.shape)}")
    if not np.all(np.isfinite(p)):
        raise InputError(source, f"{int((~np.isfinite(p)).any(1).sum())} landmark(s) are NaN or infinite")
    extent = p.max(0) - p.min(0)
    if extent.min() < 2.0:
        raise InputError(source, f"landmarks are collapsed (extent {extent[0]:.2f} x {extent[1]:.2f} px)")
    return p


def _prepare(landmarks, camera: Camera | None, source: str) -> Tensor:
    if camera is None:
        raise InputError(source, "no camera: give the colour camera (a rig or --focal)")
    p = check_landmarks(landmarks, source)
    return torch.from_numpy(camera.undistort_pixels(p)).float()


# -- the fit loop ------------------------------------------------------------------------------
@dataclass
class _FrameState:
    R: Tensor
    T: Tensor
    w_exp: Tensor
    landmarks: Tensor
    prior: Tensor | None
    b: Tensor | None = None     # the blendshape solver's weights (its channels), when it is used


def fit_frames(model: BilinearFaceModel, landmarks: Sequence, camera: Camera | None,
               translation_priors: Sequence | None = None, config: FitConfig | None = None,
               sources: Sequence[str] | None = None, lateral_prior: bool = False) -> list[FaceFit]:
    """Fit frames of one person jointly: one w_id, each frame its own (R, T) and w_exp.

    ``lateral_prior``: the translation prior weighs ``config.translation_prior_lateral`` across the
    view, as when tracking (a sequence's keyframes: on hcap demo the identity so learnt cut the face
    rotation error from 2.0 to 1.4 degrees with the true landmarks, 4.3 to 3.6 with the detector's);
    off, it is isotropic, with which a single off-centre image converges in its 10 rounds.

    Block coordinate descent, ``config.cold_start_rounds`` rounds of: (R, T) per frame | w_id over all frames |
    w_exp per frame.  Starts at R = 0 (the face looking at the camera), T = T_g or the closed-form
    estimate when a frame has no depth prior, and the weights at their prior means.

    Args:
        landmarks: N arrays (68, 2) of pixels (iBUG order, 0-based) in the colour image.
        camera: the colour camera (its distortion is removed from the landmarks first).
        translation_priors: N translations T_g (3,) in metres (or None entries / None) from depth.
    """
    cfg = config or FitConfig()
    n = len(landmarks)
    sources = list(sources) if sources is not None else [f"frame {i}" for i in range(n)]
    priors = list(translation_priors) if translation_priors is not None else [None] * n
    if len(priors) != n:
        raise InputError("translation prior", f"{len(priors)} translation priors for {n} frames")
    K = torch.as_tensor(camera.K if camera is not None else np.eye(3), dtype=torch.float32)
    energy = FaceFitEnergy(model, K, cfg, tracking=lateral_prior)
    w_id = model.id_mean.clone()
    mean_pts = model.landmarks(w_id, model.exp_mean)[0]
    states = []
    for lm_raw, Tg, src in zip(landmarks, priors, sources):
        lm = _prepare(lm_raw, camera, src)
        tg = None if Tg is None else _check_prior(Tg, src)
        T0 = tg.clone() if tg is not None else initial_translation(mean_pts, lm, K)
        if T0[2] <= 0:
            raise InputError(src, f"the face would be behind the camera (T = {T0.tolist()})")
        states.append(_FrameState(torch.eye(3), T0, model.exp_mean.clone(), lm, tg))
    active = _solved_channels(model, cfg)
    if active is not None:          # the expressions as bounded, sparse blendshapes from the neutral
        b0 = torch.zeros(int(active.sum()))
        for s in states:
            s.b = b0
            s.w_exp = BlendshapeBasis(model, w_id, active).w_exp(b0)
    with torch.no_grad():  # forward-mode autograd (jacfwd) still works inside
        for _ in range(cfg.cold_start_rounds):
            for s in states:
                pts = model.landmarks(w_id, s.w_exp)[0]
                s.R, s.T = solve_pose(energy, s.R, s.T, pts, s.landmarks, s.prior, cfg.iterations)
            w_id = solve_identity(energy, [(s.R, s.T, s.w_exp, s.landmarks) for s in states], w_id, cfg.iterations)
            if active is None:
                exp_basis = model.landmark_exp_basis(w_id)
                for s in states:
                    s.w_exp = solve_expression(energy, s.R, s.T, exp_basis, s.w_exp, s.landmarks, cfg.iterations)
                continue
            solver = BlendshapeSolver(BlendshapeBasis(model, w_id, active), cfg.expression)
            for s in states:
                s.b = fit_blendshapes(solver, s.R, s.T, s.landmarks, s.b, energy.K, energy.rw, cfg.iterations)
                s.w_exp = solver.basis.w_exp(s.b)
        fits = [_result(model, energy, w_id, s, src) for s, src in zip(states, sources)]
        if active is not None:
            for f, s in zip(fits, states):
                f.blendshapes = dict(zip(solver.basis.names, solver.basis.full(s.b).tolist()))
        return fits


def _solved_channels(model: BilinearFaceModel, cfg: FitConfig) -> np.ndarray | None:
    """The blendshape solver's channels (a bool mask), or None when the fit uses the Gaussian w_exp."""
    if cfg.expressions != "blendshapes" or model.expression_names is None or model.expression_factor is None:
        return None
    try:
        return observable_channels(model.expression_names, cfg.expression.include, cfg.expression.exclude)
    except ValueError as exc:
        raise InputError("expression channels", str(exc)) from None


def fit(landmarks, model: BilinearFaceModel, camera: Camera | None, translation_prior=None,
        config: FitConfig | None = None, source: str = "landmarks") -> FaceFit:
    """Fit the model to one image's 68 landmarks (68, 2); see :func:`fit_frames`."""
    return fit_frames(model, [landmarks], camera, [translation_prior], config, [source])[0]


def _check_prior(Tg, source: str) -> Tensor:
    t = np.asarray(Tg, dtype=np.float64).reshape(-1)
    if t.shape != (3,) or not np.all(np.isfinite(t)) or t[2] <= 0:
        raise InputError(source, f"translation prior must be 3 finite numbers (metres) with z > 0, got {t.tolist()}")
    return torch.from_numpy(t).float()


def _result(model: BilinearFaceModel, energy: FaceFitEnergy, w_id: Tensor, s: _FrameState, source: str,
            exp_basis: Tensor | None = None) -> FaceFit:
    pts = model.landmarks(w_id, s.w_exp)[0] if exp_basis is None else (exp_basis @ s.w_exp).view(N_LANDMARKS, 3)
    cam_pts = pts @ s.R.T + s.T
    d = project(cam_pts, energy.K) - s.landmarks
    names = model.expression_names
    bs = None
    if names is not None and model.expression_factor is not None:
        bs = dict(zip(names, (model.expression_factor[1:] @ s.w_exp).clamp_(0.0, 1.0).tolist()))
    return FaceFit(
        rotation=rotation_to_axis_angle(s.R), translation=s.T.double().numpy(),
        w_id=w_id.double().numpy(), w_exp=s.w_exp.double().numpy(), blendshapes=bs,
        rmse_px=math.sqrt(float((d * d).sum()) / N_LANDMARKS), landmarks_3d=cam_pts.double().numpy(), source=source)


# -- landmark files ----------------------------------------------------------------------------
def read_landmarks(path) -> np.ndarray:
    """68 landmarks (68, 2), 0-based pixels, from a 300-W ``.pts`` (1-based, converted), ``.npy`` or ``.json``
    (a list of 68 [x, y] or ``{"landmarks": [...]}``, 0-based)."""
    p = Path(path)
    if not p.is_file():
        raise InputError(p, "landmark file not found")
    suffix = p.suffix.lower()
    try:
        if suffix == ".pts":
            text = p.read_text()
            body = text[text.index("{") + 1: text.index("}")] if "{" in text else text
            pts = np.array([[float(v) for v in line.split()] for line in body.splitlines() if line.strip()]) - 1.0
        elif suffix == ".npy":
            pts = read_npy(p, "68 landmarks (68, 2)")
        elif suffix == ".json":
            d = json.loads(p.read_text())
            pts = np.asarray(d["landmarks"] if isinstance(d, dict) else d, dtype=np.float64)
        else:
            raise InputError(p, f"unknown landmark file type '{suffix}' (use .pts, .npy or .json)")
    except InputError:
        raise
    except (ValueError, KeyError, TypeError, UnicodeDecodeError) as exc:
        raise InputError(p, f"cannot read landmarks ({exc})") from None
    return check_landmarks(pts, str(p))


def crop_camera(image_path, focal_factor: float = 3.0) -> Camera:
    """A plausible camera for a face crop of unknown focal length: f = ``focal_factor`` x the larger side,
    principal point at the image centre.

    300-W crops are 2.2x the face, so f = 3x the crop side (a 19° field of view, a ~105 mm-equivalent
    portrait lens) puts an adult face at about 1 m: a plausible long-focus view.
    """
    p = Path(image_path)
    img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED) if p.is_file() else None
    if img is None:
        raise InputError(p, "cannot read the image (needed for its size)")
    h, w = img.shape[:2]
    return Camera.from_focal(focal_factor * max(w, h), (w, h))
