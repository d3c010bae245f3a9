"""Blendshape weights from 68 landmarks: a bounded, sparse, smooth and robust expression solver.

With the identity held, a face of the default model is its neutral plus a weighted sum of the
ARKit blendshapes (the expression factor's rows are the neutral and each shape at weight 1), so the
landmarks are affine in the blendshape weights b:

    X(b) = X₀ + D b,        w_exp(b) = u₀ + Mᵀ b      (u₀ the neutral's row, M the shapes' rows − u₀)

The energy of one frame (an ``nn.Module``, :class:`ExpressionEnergy`) over the *observable* channels:

    E(b) = Σ_k ω_k ‖Π(R·X_k(b) + T) − p_k‖² / 68  +  λ_s ‖b − b_prev‖²  +  λ_2 ‖b‖²  +  λ_1 Σ b,
    0 ≤ b ≤ 1

* bounded: the weights are what rigs and ARKit consumers accept, [0, 1], as constraints (a box QP),
  not a clamp after the fact;
* sparse: λ_1 Σ b is the L1 norm on the box (b ≥ 0): a channel the landmarks do not ask for stays
  exactly 0 instead of taking up noise;
* smooth: λ_s ‖b − b_prev‖² ties a tracked frame to the previous one (the face's E_smooth, as the
  body has one); on a whole take (the offline stage, :meth:`hcap.face.tracker.FaceTracker.smooth`)
  λ_o Σ_t ‖b_t − b_{t−1}‖² ties every frame to the frames before *and* after, all frames' weights
  solved as one box QP (:func:`solve_box_qp_chain`): smoothing without the causal term's lag;
* robust: the point weights ω_k are Huber's IRLS weights of the current point distances (1 within
  ``huber_px``, ``huber_px / d`` beyond), recomputed every round, so one bad landmark pulls linearly,
  not quadratically;
* observable: channels 68 landmarks cannot see (:data:`UNOBSERVABLE`: gaze, cheek puff, tongue, ...)
  are not unknowns at all and stay 0, unless :class:`ExpressionConfig` ``include`` names them.

One Gauss–Newton step linearises the perspective division (the points are affine in b, only Π is
not) and the box QP ``min ½ bᵀHb + qᵀb, 0 ≤ b ≤ 1`` is solved by :func:`solve_box_qp` (projected
Newton on the free set, monotone by backtracking).  Its closed-form Jacobian is tested against
``torch.func.jacfwd`` of :meth:`ExpressionEnergy.residuals`.  :class:`hcap.face.tracker.FaceTracker`
composes it with the (R, T) block (``FitConfig.expressions = "blendshapes"``, the default).

Example:
    >>> from hcap.face.model import BilinearFaceModel
    >>> m = BilinearFaceModel.load("default")
    >>> mask = observable_channels(m.expression_names)
    >>> int(mask.sum()), bool(mask[m.expression_names.index("tongueOut")])
    (38, False)
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch
from torch import Tensor, nn

N_POINTS = 68

#: ARKit channels the 68 iBUG landmarks cannot see, with the reason; they stay 0 by default.
UNOBSERVABLE: dict[str, str] = {
    **{f"eyeLook{d}{s}": "gaze: the 68 points have no pupils (the lids' share of it reads as blink/wide)"
       for d in ("Down", "In", "Out", "Up") for s in ("Left", "Right")},
    "cheekPuff": "bulges along the view axis; across the image it moves the lip corners by < 3 mm",
    "cheekSquintLeft": "moves only jaw-line contour points, the detector's least certain ones, by < 4 mm",
    "cheekSquintRight": "moves only jaw-line contour points, the detector's least certain ones, by < 4 mm",
    "jawForward": "moves the chin along the view axis (1.5 mm across the image)",
    "mouthClose": "a corrective for jawOpen (lips closed with the jaw open); alone it is jawOpen reversed",
    "tongueOut": "no landmark is on the tongue",
}


def observable_channels(names: Sequence[str], include: Sequence[str] = (), exclude: Sequence[str] = ()) -> np.ndarray:
    """(len(names),) bool: the channels solved for, i.e. all but :data:`UNOBSERVABLE`, plus ``include``,
    minus ``exclude``.  Unknown names in ``include`` / ``exclude`` raise ValueError."""
    names = list(names)
    for n in (*include, *exclude):
        if n not in names:
            raise ValueError(f"unknown blendshape {n!r} (the model has {len(names)}: {', '.join(names[:4])}, ...)")
    return np.array([(n not in UNOBSERVABLE or n in include) and n not in exclude for n in names])


@dataclass
class ExpressionConfig:
    """Weights of the blendshape solver (relative to the mean squared pixel error over the 68 points)."""

    # Temporal term λ_s ‖b − b_prev‖²: on 90 simulated frames with 1 px landmark noise (tests), 0.1 / 1 / 3 / 10
    # give a jitter of 12 / 3.4 / 1.9 / 1.4x the truth's and a mean r of 0.93 / 0.97 / 0.94 / 0.93 (a blink
    # lasts ~4 frames: stronger smoothing starts to flatten it).
    lambda_smooth: float = 3.0
    # L1 (sparsity) λ_1 Σ b, in the mean squared pixel error: on the same frames 0.02 / 0.5 / 1 / 2 leave a
    # mean weight of 0.048 / 0.012 / 0.006 / 0.004 on the channels that are 0 in the truth; at 2 the
    # smallest true channels (mouthStretch) are shrunk to r 0.33.
    lambda_sparse: float = 1.0
    # Ridge λ_2 ‖b‖²: keeps the QP strictly convex when channels are nearly collinear (smile vs dimple).
    lambda_l2: float = 0.01
    # Huber threshold of a landmark's distance (px): beyond it the point's weight falls as huber_px / d.
    huber_px: float = 4.0
    # Projected-Newton iterations of the box QP per Gauss–Newton step.  Warm-started from the last
    # round's weights, 2 gave the figures of 8 on hcap demo (r, MAE, jitter to 0.001) at ~12 % less
    # time a tracked frame; 1 as well, with occasional steps short of the optimum.
    qp_iterations: int = 2
    # The offline stage (a whole take, FaceTracker.smooth; capture's default, --realtime skips it):
    # λ_o ‖b_t − b_{t−1}‖² over every consecutive pair of tracked frames, the past and the future
    # alike, so it smooths without the causal term's lag.  0: off (the tracked weights as they are).
    # On hcap demo, true landmarks + 1 px / the detector's: 10 / 30 / 100 give a jitter of 0.97 / 0.75 /
    # 0.56 / 1.95 / 1.28 / 0.83x the truth's; from 100 the blinks (the fastest channel, ~4 frames)
    # flatten (r 0.99 / 0.98 / 0.94 with true landmarks), at 30 the mean r is the highest (0.904).
    offline_smooth: float = 30.0
    # Rounds of the offline stage: each re-weights the points (Huber), moves every frame's (R, T) by
    # one LM step with its weights held, then solves the take's weights in one box QP.
    offline_rounds: int = 2
    # Channels solved in addition to / removed from the observable set (ARKit names).
    include: tuple[str, ...] = ()
    exclude: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if min(self.lambda_smooth, self.lambda_sparse, self.lambda_l2, self.offline_smooth) < 0:
            raise ValueError("the expression solver's λ weights must be non-negative")
        if not self.huber_px > 0:
            raise ValueError(f"huber_px must be positive, got {self.huber_px}")
        if self.qp_iterations < 1 or self.offline_rounds < 1:
            raise ValueError("qp_iterations and offline_rounds must be at least 1")
        self.include, self.exclude = tuple(self.include), tuple(self.exclude)


# -- the blendshape basis of one identity -----------------------------------------------------------
class BlendshapeBasis:
    """The landmarks of one identity as an affine function of the blendshape weights.

    ``X0`` (3, 68) the neutral's landmarks (channel-major), ``D`` (3, 68, k) each solved channel's
    landmark displacement at weight 1, ``active`` (n_names,) bool the solved channels, ``u0``
    (n_exp,) and ``M`` (k, n_exp) with w_exp(b) = u0 + Mᵀ b.

    Args:
        model: a :class:`hcap.face.model.BilinearFaceModel` with named blendshapes.
        w_id: (n_id,) the held identity.
        active: (n_names,) bool mask of the channels to solve (default :func:`observable_channels`).
    """

    def __init__(self, model, w_id: Tensor, active: np.ndarray | None = None):
        if model.expression_factor is None or model.expression_names is None:
            raise ValueError("the blendshape solver needs a face model with named blendshapes")
        U = model.expression_factor.double()                                      # (1 + n_names, n_exp)
        self.names = list(model.expression_names)
        self.active = observable_channels(self.names) if active is None else np.asarray(active, bool)
        if self.active.shape != (len(self.names),):
            raise ValueError(f"active must be ({len(self.names)},) bool, got {self.active.shape}")
        idx = torch.from_numpy(np.flatnonzero(self.active))
        self.index = idx
        B = model.landmark_exp_basis(torch.as_tensor(w_id, dtype=torch.float32).reshape(-1)).double()  # (204, n_exp)
        self.u0 = U[0].float()
        self.M = (U[1:][idx] - U[0]).float()                                      # (k, n_exp)
        X0 = (B @ U[0]).reshape(N_POINTS, 3)
        D = (B @ (U[1:][idx] - U[0]).T).reshape(N_POINTS, 3, len(idx))
        self.X0 = X0.T.float().contiguous()                                       # (3, 68)
        self.D = D.permute(1, 0, 2).float().contiguous()                          # (3, 68, k)
        self.D_flat = self.D.view(3, -1)
        self.k = len(idx)

    def w_exp(self, b: Tensor) -> Tensor:
        """Expression weights (n_exp,) of the solved channels' weights b (k,)."""
        return torch.addmv(self.u0, self.M.T, b)

    def full(self, b: Tensor) -> Tensor:
        """All channels' weights (n_names,): b at the solved ones, 0 elsewhere."""
        out = torch.zeros(len(self.names), dtype=b.dtype)
        out[self.index] = b
        return out

    def from_w_exp(self, w_exp: Tensor, factor: Tensor) -> Tensor:
        """The solved channels' weights (k,) of a w_exp (its coefficients over the expression factor's
        rows, clamped to [0, 1]): a warm start from a fit made without this solver."""
        return (factor[1:] @ w_exp)[self.index].clamp(0.0, 1.0)


# -- the energy ------------------------------------------------------------------------------------
class ExpressionEnergy(nn.Module):
    """E(b) of one frame as a module (the reference the closed-form solver is tested against).

    ``residuals(b, R, T, landmarks, b_prev, point_weights)`` is the stacked vector of the smooth part
    (reprojection, temporal, ridge) whose squared norm plus λ_1 Σ b is ``forward``.
    """

    def __init__(self, basis: BlendshapeBasis, K: Tensor, config: ExpressionConfig, rw: float = 1 / math.sqrt(N_POINTS)):
        super().__init__()
        self.basis, self.config, self.rw = basis, config, rw
        self.register_buffer("K", torch.as_tensor(K, dtype=torch.float32).reshape(3, 3))

    def residuals(self, b: Tensor, R: Tensor, T: Tensor, landmarks: Tensor, b_prev: Tensor | None = None,
                  point_weights: Tensor | None = None) -> Tensor:
        X = self.basis.X0 + torch.matmul(self.basis.D, b)             # (3, 68)
        C = R @ X + T[:, None]
        uv = C[:2] / C[2:3] * self.K.diagonal()[:2, None] + self.K[:2, 2:3]
        r = (uv - landmarks.T) * self.rw                                          # (2, 68)
        if point_weights is not None:
            r = r * point_weights.sqrt()
        parts = [r.reshape(-1), math.sqrt(self.config.lambda_l2) * b]
        if b_prev is not None and self.config.lambda_smooth > 0:
            parts.append(math.sqrt(self.config.lambda_smooth) * (b - b_prev))
        return torch.cat(parts)

    def forward(self, b: Tensor, R: Tensor, T: Tensor, landmarks: Tensor, b_prev: Tensor | None = None,
                point_weights: Tensor | None = None) -> Tensor:
        r = self.residuals(b, R, T, landmarks, b_prev, point_weights)
        return r @ r + self.config.lambda_sparse * b.sum()


def huber_weights(distances: Tensor, delta: float) -> Tensor:
    """IRLS weights of Huber's loss for point distances (N,): 1 within ``delta``, delta / d beyond.

    Example:
        >>> huber_weights(torch.tensor([1.0, 8.0]), 4.0).tolist()
        [1.0, 0.5]
    """
    return (delta / distances.clamp_min(1e-12)).clamp_(max=1.0)


# -- the box QP ------------------------------------------------------------------------------------
def solve_box_qp(H: Tensor, q: Tensor, x0: Tensor, lo: float = 0.0, hi: float = 1.0, iterations: int = 8) -> Tensor:
    """argmin ½ xᵀHx + qᵀx subject to lo ≤ x ≤ hi (H (n, n) symmetric positive definite).

    Projected Newton (Bertsekas): the variables at a bound whose gradient pushes outwards are held,
    the Newton step is taken on the others, the result projected onto the box, halved until the
    objective does not rise.  Exact once the active set is right (2-4 iterations here).  In numpy, in
    the inputs' precision: the problem is ~40 unknowns, where torch's per-op cost (masked indexing,
    dtype conversions: ~20-30 µs each) would dominate.

    Example:
        >>> H = torch.eye(2); q = torch.tensor([-2.0, 0.5])      # unconstrained optimum (2, -0.5)
        >>> solve_box_qp(H, q, torch.zeros(2)).tolist()
        [1.0, 0.0]
    """
    Hn, qn = H.detach().numpy(), q.detach().numpy()
    x = np.minimum(np.maximum(x0.detach().numpy().astype(Hn.dtype, copy=False), lo), hi)
    tol = 1e-6 if Hn.dtype == np.float32 else 1e-13
    solve = np.linalg.solve
    grad = Hn @ x + qn
    f = None
    for _ in range(iterations):
        at_lo, at_hi = x <= lo, x >= hi
        free = ~((at_lo & (grad > 0)) | (at_hi & (grad < 0)))
        idx = np.flatnonzero(free)
        if len(idx) == 0:
            break
        try:
            step_f = solve(Hn[np.ix_(idx, idx)], -grad[idx])
        except np.linalg.LinAlgError:
            break
        xf = x[idx] + step_f
        if xf.min() >= lo and xf.max() <= hi:     # inside the box: the exact minimiser with the rest held
            xn = x.copy()
            xn[idx] = xf
            gn = Hn @ xn + qn
            held = ~free
            if (gn[held & at_lo] >= 0).all() and (gn[held & at_hi] <= 0).all():
                return torch.from_numpy(xn)      # KKT: every held gradient points outwards
            x, grad, f = xn, gn, None
            continue
        if f is None:
            f = float(x @ (0.5 * (grad + qn)))
        step = np.zeros_like(x)
        step[idx] = step_f
        alpha, accepted = 1.0, False
        for _try in range(6):
            xn = np.minimum(np.maximum(x + alpha * step, lo), hi)
            gn = Hn @ xn + qn
            fn = float(xn @ (0.5 * (gn + qn)))
            if fn <= f + tol * (1.0 + abs(f)):
                accepted = True
                break
            alpha *= 0.5
        if not accepted:
            break
        x, grad, f = xn, gn, fn
    return torch.from_numpy(x)


def _chain_matvec(H: np.ndarray, link: np.ndarray, x: np.ndarray) -> np.ndarray:
    """A x of the take's Hessian: blockdiag(H_t) + the chain Laplacian of ``link`` (pair weights) ⊗ I."""
    y = np.einsum("tij,tj->ti", H, x)
    d = link[:, None] * (x[1:] - x[:-1])                     # (F - 1, k)
    y[:-1] -= d
    y[1:] += d
    return y


def _chain_newton_step(H: np.ndarray, link: np.ndarray, free: np.ndarray, g: np.ndarray) -> np.ndarray:
    """The Newton step −A_ff⁻¹ g_f of the take's Hessian restricted to the ``free`` (F, k) variables (0
    at the others): block-tridiagonal elimination (the blocks H_t, the couplings −link_t·I between
    consecutive frames), forward then back, O(F k³) and a few small numpy ops a frame."""
    F, k = free.shape
    fr = free.astype(np.float64)
    deg = np.zeros(F)
    deg[:-1] += link
    deg[1:] += link
    A = H * (fr[:, :, None] * fr[:, None, :])
    A[:, np.arange(k), np.arange(k)] += np.where(free, deg[:, None], 1.0)
    c = -link[:, None] * fr[:-1] * fr[1:]                    # (F − 1, k) couplings of the free pairs
    y = np.where(free, -g, 0.0)
    Sinv = np.empty_like(A)
    Sinv[0] = np.linalg.inv(A[0])
    for t in range(1, F):                                    # S_t = A_t − C Sₜ₋₁⁻¹ C, C = diag(c)
        Sinv[t] = np.linalg.inv(A[t] - Sinv[t - 1] * np.outer(c[t - 1], c[t - 1]))
        y[t] -= c[t - 1] * (Sinv[t - 1] @ y[t - 1])
    x = np.empty_like(y)
    x[-1] = Sinv[-1] @ y[-1]
    for t in range(F - 2, -1, -1):
        x[t] = Sinv[t] @ (y[t] - c[t] * x[t + 1])
    return x


def solve_box_qp_chain(H: np.ndarray, q: np.ndarray, x0: np.ndarray, link: np.ndarray, lo: float = 0.0,
                       hi: float = 1.0, iterations: int = 12) -> np.ndarray:
    """argmin Σ_t (½ x_tᵀH_t x_t + q_tᵀx_t) + ½ Σ_t link_t ‖x_{t+1} − x_t‖²,  lo ≤ x ≤ hi: the box QP of
    a whole take's frames (H (F, k, k) symmetric positive definite, q (F, k), x0 (F, k) the start,
    link (F − 1,) ≥ 0 each consecutive pair's weight, 0 where the take breaks).

    :func:`solve_box_qp`'s projected Newton over all F·k variables at once: the Newton step on the
    free set is one block-tridiagonal solve (O(F k³), linear in the take's length), so the
    temporal term ties every frame to its past *and* its future (no lag) and the optimum is exact,
    not a sweep's approximation.  float64 numpy.

    Example:
        >>> H = np.tile(np.eye(1), (3, 1, 1)); q = -np.array([[0.0], [1.5], [0.0]])   # a spike at t = 1
        >>> solve_box_qp_chain(H, q, np.zeros((3, 1)), np.array([1.0, 1.0])).round(3).ravel().tolist()
        [0.375, 0.75, 0.375]
        >>> solve_box_qp_chain(H, 2 * q, np.zeros((3, 1)), np.array([1.0, 1.0])).round(3).ravel().tolist()
        [0.5, 1.0, 0.5]

        (the second spike's frame is held at the box's bound, 1; both checked against scipy's L-BFGS-B)
    """
    H, q = np.asarray(H, np.float64), np.asarray(q, np.float64)
    link = np.asarray(link, np.float64)
    if H.ndim != 3 or H.shape[1:] != (q.shape[1],) * 2 or q.shape != np.shape(x0) or link.shape != (len(q) - 1,):
        raise ValueError(f"need H (F, k, k), q and x0 (F, k), link (F - 1,); got {H.shape}, {q.shape}, "
                         f"{np.shape(x0)}, {link.shape}")
    x = np.clip(np.asarray(x0, np.float64), lo, hi)
    grad = _chain_matvec(H, link, x) + q
    f = float(np.sum(x * (0.5 * (grad + q))))
    for _ in range(iterations):
        at_lo, at_hi = x <= lo, x >= hi
        free = ~((at_lo & (grad > 0)) | (at_hi & (grad < 0)))
        if not free.any():
            break
        try:
            step = _chain_newton_step(H, link, free, grad)
        except np.linalg.LinAlgError:
            break
        alpha, accepted = 1.0, False
        for _try in range(8):
            xn = np.clip(x + alpha * step, lo, hi)
            gn = _chain_matvec(H, link, xn) + q
            fn = float(np.sum(xn * (0.5 * (gn + q))))
            if fn <= f + 1e-12 * (1.0 + abs(f)):
                accepted = True
                break
            alpha *= 0.5
        if not accepted:
            break
        converged = f - fn <= 1e-10 * (1.0 + abs(f))
        x, grad, f = xn, gn, fn
        if converged:
            break
    return x


# -- the solver ------------------------------------------------------------------------------------
class BlendshapeSolver:
    """One Gauss–Newton step of :class:`ExpressionEnergy` in closed form, solved as a box QP.

    Works on camera-space quantities a tracker already has (channel-major, as in
    :class:`hcap.face.tracker.HeldIdentityProblem`): the rotation R, ``iz`` (68,) = 1 / C_z, ``xy``
    (2, 68) = C_xy / C_z and the weighted residual ``r`` (136,) = ω^½·rw·(Π(C) − p) (u of the 68 points,
    then v), with ``f2w`` (2, 68) = ω^½·rw·(fx, fy) per point.

    Args:
        basis: the identity's :class:`BlendshapeBasis`.
        config: the weights.
    """

    def __init__(self, basis: BlendshapeBasis, config: ExpressionConfig):
        self.basis, self.config = basis, config
        k = basis.k
        self.ridge = config.lambda_l2 * torch.eye(k)
        self.ridge_smooth = (config.lambda_l2 + config.lambda_smooth) * torch.eye(k)
        self.half_l1 = torch.full((k,), 0.5 * config.lambda_sparse)

    def jacobian(self, R: Tensor, iz: Tensor, xy: Tensor, f2w: Tensor) -> tuple[Tensor, Tensor]:
        """(J (136, k), R·D (3, 68, k)): d r / d b of the reprojection rows."""
        RD = torch.mm(R, self.basis.D_flat).view(3, N_POINTS, self.basis.k)
        fi = (f2w * iz).unsqueeze(-1)
        J = (fi * torch.addcmul(RD[:2], xy.unsqueeze(-1), RD[2:3], value=-1.0)).view(2 * N_POINTS, -1)
        return J, RD

    def quadratic(self, b: Tensor, J: Tensor, r: Tensor) -> tuple[np.ndarray, np.ndarray]:
        """(H (k, k), q (k,)) float64 of one frame's linearised energy at b without its temporal term,
        ½ xᵀHx + qᵀx (+ const): the frame's share of the take's QP (:func:`solve_box_qp_chain`)."""
        Jn, rn, bn = J.double().numpy(), r.double().numpy(), b.double().numpy()
        JtJ = Jn.T @ Jn
        H = JtJ + self.config.lambda_l2 * np.eye(self.basis.k)
        return H, Jn.T @ rn - JtJ @ bn + 0.5 * self.config.lambda_sparse

    def step(self, b: Tensor, J: Tensor, r: Tensor, b_prev: Tensor | None) -> Tensor:
        """The weights minimising the linearised energy at b (k,) with reprojection Jacobian J and residual r."""
        Jt = J.T
        JtJ = Jt @ J
        # ‖r + J (x − b)‖² + λ_2‖x‖² + λ_s‖x − b_prev‖² + λ_1 Σx = xᵀHx + 2 qᵀx + const.
        q = torch.addmv(self.half_l1, Jt, r) - JtJ @ b
        if b_prev is not None and self.config.lambda_smooth > 0:
            H = JtJ + self.ridge_smooth
            q = q - self.config.lambda_smooth * b_prev
        else:
            H = JtJ + self.ridge
        return solve_box_qp(H, q, b, 0.0, 1.0, self.config.qp_iterations)


def fit_blendshapes(solver: BlendshapeSolver, R: Tensor, T: Tensor, landmarks: Tensor, b: Tensor, K: Tensor,
                    rw: float, steps: int = 1, b_prev: Tensor | None = None) -> Tensor:
    """``steps`` robust Gauss–Newton box-QP steps of the weights b (k,) of one frame with the pose
    (R (3, 3), T (3,)) held, from scratch (no tracker state): the keyframes' expression block.

    Each step re-weights the points by Huber's IRLS weights at the current b.
    """
    basis = solver.basis
    f2, c2 = K.diagonal()[:2, None], K[:2, 2:3]
    for _ in range(steps):
        C = R @ (basis.X0 + torch.matmul(basis.D, b)) + T[:, None]
        iz = C[2].reciprocal()
        xy = C[:2] * iz
        e = xy * f2 + c2 - landmarks.T                                            # (2, 68) pixels
        sw = huber_weights(e.norm(dim=0), solver.config.huber_px).sqrt()
        J, _ = solver.jacobian(R, iz, xy, f2 * (rw * sw))
        b = solver.step(b, J, (e * (rw * sw)).reshape(-1), b_prev)
    return b
