"""Tracking a face with its identity held: :class:`FaceTracker` and its fast path :class:`HeldIdentityProblem`.

The identity comes from a few keyframes (:func:`hcap.face.fitting.fit_frames`), then every frame runs
the (R, T) | expression blocks of :class:`hcap.face.fitting.FaceFitEnergy` warm-started from the
previous frame: the expressions by the blendshape solver (:mod:`hcap.face.expressions`, the default)
or the method's Gaussian w_exp block.  :class:`HeldIdentityProblem` runs those blocks in closed form
with few tensor ops (the identity-contracted landmark basis precomputed once, each accepted step's
residual reused as the next block's linearisation point); ``jacobian="autograd"`` runs the same
rounds with autograd Jacobians, the reference the tests compare it with frame by frame.

:meth:`FaceTracker.smooth` is the offline stage over a tracked take (capture's default): the
identity re-fitted over all its frames, then the frames' blendshape weights solved together with a
temporal term to the frames before and after (no lag), alternating with each frame's (R, T).
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np
import torch
from torch import Tensor

from hcap.camera import Camera
from hcap.errors import InputError
from hcap.face.expressions import (BlendshapeBasis, BlendshapeSolver, ExpressionEnergy, huber_weights,
                                   solve_box_qp_chain)
from hcap.face.fitting import (FaceFit, FaceFitEnergy, FitConfig, _check_prior, _FrameState, _prepare, _result,
                               _retract_pose, _solved_channels, autograd_linearization, fit_frames, initial_translation,
                               project, solve_expression, solve_identity, solve_pose)
from hcap.face.model import N_LANDMARKS, BilinearFaceModel
from hcap.optim.lm import Linearization, levenberg_marquardt
from hcap.so3 import GENERATORS as _GEN
from hcap.so3 import rodrigues_fast, rotation_to_axis_angle

_EYE3 = torch.eye(3)


class HeldIdentityPoint:
    """One point (R, T, w_exp) of a frame's fit with w_id held, and everything its block linearisations
    and the next block reuse (the accepted step's residual is the next block's linearisation point).

    ``R`` (3, 3), ``T`` (3,), ``d`` (n_exp,) = w_exp − μ_exp (w_exp itself is only needed for the result);
    channel-major ``RP`` (3, 68) rotated model points R·X, ``C`` (3, 68) camera points R·X + T, ``iz``
    (68,) = 1 / C_z, ``xy`` (2, 68) = C_xy / C_z; ``r`` (136,) the weighted pixel residuals (u of the 68
    points, then v) and ``reproj`` = ‖r‖²; ``Pd`` = λ_exp Σ⁻¹ d; the prior costs ``c_t`` (translation)
    and ``c_exp`` (expression); costs are Python floats.  ``RB`` (3, 68, n_exp) = R·B is set by the
    expression block's linearisation for its retraction.  ``b`` (k,): the solved blendshape weights
    when the problem has a :class:`hcap.face.expressions.BlendshapeSolver`.
    """

    __slots__ = ("R", "T", "d", "RP", "C", "iz", "xy", "r", "reproj", "Pd", "c_t", "c_exp", "RB", "b")

    def pose_cost(self) -> float:
        return self.reproj + self.c_t

    def exp_cost(self) -> float:
        return self.reproj + self.c_exp


class HeldIdentityProblem:
    """The (R, T) and w_exp blocks of :class:`FaceFitEnergy` for frames of one identity, in closed form
    with few tensor ops: a tracked frame is ~300 of them, and torch's per-op dispatch (~1-2 µs), not
    the arithmetic, is what costs.  Same energy, same Levenberg–Marquardt rule
    (:func:`levenberg_marquardt`) as :func:`solve_pose` / :func:`solve_expression`; tests check its
    normal equations against autograd and a tracked sequence against the autograd tracker.

    With w_id held the landmarks are linear in w_exp: X = B w, B = ``model.landmark_exp_basis(w_id)``,
    kept channel-major (3, 68, n_exp) so that R·B is one (3, 3) @ (3, 68·n_exp) product.

    With ``expressions`` (a :class:`hcap.face.expressions.BlendshapeSolver` of the same identity) the
    w_exp block is that solver's bounded, sparse, smooth step instead, and every round re-weights the
    points by Huber's IRLS weights (both blocks then see the same robust reprojection term).

    Args:
        energy: the fit's energy (model, camera, weights).
        exp_basis: (68·3, n_exp) the identity-contracted landmark basis.
        expressions: the blendshape solver, or None for the method's w_exp block.
    """

    def __init__(self, energy: FaceFitEnergy, exp_basis: Tensor, expressions: BlendshapeSolver | None = None):
        m, n = energy.model, energy.model.n_exp
        self.energy, self.n = energy, n
        self.B = exp_basis.reshape(N_LANDMARKS, 3, n).transpose(0, 1).contiguous()      # (3, 68, n)
        self.B_flat = self.B.view(3, N_LANDMARKS * n)
        self.mean = m.exp_mean
        self.P = energy.exp_precision                                                   # λ_exp Σ⁻¹ (n, n)
        self.f2w = energy.f2w[:, None]                                                  # (2, 1) rw·(fx, fy)
        self.lt = energy.sqrt_lt ** 2
        # The translation prior's rows: A += λ_t S̄ S̄ᵀ, g += λ_t S̄ (T − T_g), S̄ = [0; diag(a)] (6, 3),
        # a the per-axis weights (translation_prior_lateral across the view, 1 along it).
        self.a2 = energy.prior_axes ** 2                                                  # per-axis weights
        self.S = torch.zeros(6, 3)
        self.S[3:] = self.lt * torch.diag(self.a2)
        self.A_prior = torch.zeros(6, 6)
        self.A_prior[3:, 3:] = self.lt * torch.diag(self.a2)
        # d C / d (δ, t) at each point, (6, 3, 68) = E (18, 3) @ RP (3, 68) + G0: the rotation columns
        # are e_k × RP (the update is exp(δ)·R), the translation columns e_k.
        E = torch.zeros(6, 3, 3)
        E[:3] = -_GEN.permute(1, 0, 2)            # (e_k × q)_c = -Σ_d GEN[c, k, d] q_d
        self.E = E.reshape(18, 3)
        G0 = torch.zeros(6, 3, 1)
        G0[3:, :, 0] = _EYE3
        self.G0 = G0.reshape(18, 1)
        self.blend = None if m.expression_factor is None else m.expression_factor[1:].contiguous()
        self.names = m.expression_names if self.blend is not None else None
        self.damping = energy.config.damping
        self.expressions = expressions
        self.f2 = energy.f2[:, None]

    # -- frames and points ------------------------------------------------------------------------
    def frame(self, landmarks: Tensor, translation_prior: Tensor | None) -> tuple:
        """A frame's data: -(landmarks − c)·rw as (2, 68) (so r = xy·f·rw + that), T_g (None: no prior
        term), the prior's constant gradient part −λ_t S̄ T_g, the per-point f·rw (2, 68 or 1) and
        c − landmarks (2, 68) (unweighted, for the robust weights)."""
        e = self.energy
        c_lm = (e.c2 - landmarks).T.contiguous()
        neg_lmw = c_lm * e.rw
        if translation_prior is None or e.config.lambda_translation == 0:
            return neg_lmw, None, None, self.f2w, c_lm
        return neg_lmw, translation_prior, torch.mv(self.S, translation_prior).neg_(), self.f2w, c_lm

    def reweighted(self, frame: tuple, x: HeldIdentityPoint) -> tuple:
        """The frame with its points weighted by Huber's IRLS weights at x (distances in pixels)."""
        _, tg, g_prior, _, c_lm = frame
        dist = torch.addcmul(c_lm, x.xy, self.f2).square_().sum(0).sqrt_()
        sw = huber_weights(dist, self.expressions.config.huber_px).sqrt_()
        return c_lm * (sw * self.energy.rw), tg, g_prior, self.f2w * sw, c_lm

    def point(self, R: Tensor, T: Tensor, w: Tensor, frame) -> HeldIdentityPoint:
        """Evaluate (R (3, 3), T (3,), w_exp (n,)) on a frame from scratch."""
        x = HeldIdentityPoint()
        x.R, x.T, x.d, x.b = R, T, w - self.mean, None
        x.RP = R @ torch.matmul(self.B, w)
        x.Pd = torch.mv(self.P, x.d)
        x.c_exp = float(x.d @ x.Pd)
        return self._finish(x, x.RP + T[:, None], frame)

    def moved_to(self, x: HeldIdentityPoint, frame) -> HeldIdentityPoint:
        """The same (R, T, w_exp) on another frame (a warm start): only the residual and T_g's term change."""
        y = HeldIdentityPoint()
        y.R, y.T, y.d, y.RP, y.C, y.iz, y.xy, y.Pd, y.c_exp = x.R, x.T, x.d, x.RP, x.C, x.iz, x.xy, x.Pd, x.c_exp
        y.b = x.b
        return self._residual(y, frame)

    def _finish(self, x: HeldIdentityPoint, C: Tensor, frame) -> HeldIdentityPoint:
        x.C = C
        x.iz = C[2].reciprocal()
        x.xy = C[:2] * x.iz
        return self._residual(x, frame)

    def _residual(self, x: HeldIdentityPoint, frame) -> HeldIdentityPoint:
        neg_lmw, tg, _, f2w, _ = frame
        x.r = torch.addcmul(neg_lmw, x.xy, f2w).view(-1)
        x.reproj = float(x.r @ x.r)
        if tg is None:
            x.c_t = 0.0
        else:
            dt = x.T - tg
            x.c_t = self.lt * float(dt @ (self.a2 * dt))
        return x

    # Both blocks' Jacobians are rw · d project / d C applied to D = d C / d params: the row u of a
    # point is rw·f_u / z · (D_u − xy_u·D_z).

    # -- the (R, T) block -------------------------------------------------------------------------
    def pose_block(self, frame):
        """(linearize, cost, retract) for :func:`levenberg_marquardt` over x = :class:`HeldIdentityPoint`."""
        _, tg, g_prior, f2w, _ = frame

        def linearize(x: HeldIdentityPoint) -> Linearization:
            G = torch.addmm(self.G0, self.E, x.RP).view(6, 3, N_LANDMARKS)
            J = ((f2w * x.iz) * torch.addcmul(G[:, :2], x.xy, G[:, 2:3], value=-1.0)).view(6, -1)  # Jᵀ (6, 136)
            Jt = J.T
            if tg is None:
                return Linearization(J @ Jt, torch.mv(J, x.r), x.reproj)
            g = torch.addmv(torch.addmv(g_prior, self.S, x.T), J, x.r)
            return Linearization(torch.addmm(self.A_prior, J, Jt), g, x.pose_cost())

        def retract(x: HeldIdentityPoint, s: Tensor) -> HeldIdentityPoint:
            dR = rodrigues_fast(s[:3])
            y = HeldIdentityPoint()
            y.R, y.T, y.d, y.Pd, y.c_exp, y.b = dR @ x.R, x.T + s[3:], x.d, x.Pd, x.c_exp, x.b
            y.RP = dR @ x.RP
            return self._finish(y, y.RP + y.T[:, None], frame)

        return linearize, HeldIdentityPoint.pose_cost, retract

    # -- the w_exp block --------------------------------------------------------------------------
    def exp_block(self, frame):
        """(linearize, cost, retract) of the expression block over x = :class:`HeldIdentityPoint`."""
        f2w = frame[3]

        def linearize(x: HeldIdentityPoint) -> Linearization:
            RB = x.RB = torch.mm(x.R, self.B_flat).view(3, N_LANDMARKS, self.n)          # d C / d w_exp
            fi = (f2w * x.iz).unsqueeze(-1)
            Jt = (fi * torch.addcmul(RB[:2], x.xy.unsqueeze(-1), RB[2:3], value=-1.0)).view(2 * N_LANDMARKS, -1).T
            return Linearization(torch.addmm(self.P, Jt, Jt.T), torch.addmv(x.Pd, Jt, x.r), x.exp_cost())

        def retract(x: HeldIdentityPoint, s: Tensor) -> HeldIdentityPoint:
            y = HeldIdentityPoint()
            y.R, y.T, y.c_t, y.b = x.R, x.T, x.c_t, None
            y.d = x.d + s
            y.Pd = torch.addmv(x.Pd, self.P, s)
            y.c_exp = float(y.d @ y.Pd)
            # Linear in w: the points move by R·B·s.
            y.RP = torch.addmv(x.RP.view(-1), x.RB.view(3 * N_LANDMARKS, -1), s).view(3, N_LANDMARKS)
            return self._finish(y, y.RP + y.T[:, None], frame)

        return linearize, HeldIdentityPoint.exp_cost, retract

    # -- the rounds -------------------------------------------------------------------------------
    def solve(self, x: HeldIdentityPoint, frame, rounds: int, iterations: int,
              b_prev: Tensor | None = None) -> HeldIdentityPoint:
        """``rounds`` of block coordinate descent (R, T) | w_exp from x, ``iterations`` LM steps per block.

        With the blendshape solver: each round first re-weights the points (Huber, at x), then the
        (R, T) block, then one bounded step of the weights b tied to ``b_prev`` (the previous frame's).
        """
        if self.expressions is None:
            pose, exp = self.pose_block(frame), self.exp_block(frame)
            for _ in range(rounds):
                x = levenberg_marquardt(pose[0], pose[1], x, pose[2], iterations, self.damping)[0]
                x = levenberg_marquardt(exp[0], exp[1], x, exp[2], iterations, self.damping)[0]
            return x
        for _ in range(rounds):
            fw = self.reweighted(frame, x)
            x = self._residual(x, fw)
            pose = self.pose_block(fw)
            x = levenberg_marquardt(pose[0], pose[1], x, pose[2], iterations, self.damping)[0]
            x = self.blendshape_step(x, fw, b_prev)
        return self._residual(x, frame)

    def blendshape_point(self, R: Tensor, T: Tensor, b: Tensor, frame) -> HeldIdentityPoint:
        """:meth:`point` of blendshape weights b (k,) of the solver's channels."""
        x = self.point(R, T, self.expressions.basis.w_exp(b), frame)
        x.b = b
        return x

    def blendshape_step(self, x: HeldIdentityPoint, frame, b_prev: Tensor | None) -> HeldIdentityPoint:
        """One Gauss–Newton step of the blendshape weights (a box QP) from x; the points move by R·D·Δb."""
        solver = self.expressions
        J, RD = solver.jacobian(x.R, x.iz, x.xy, frame[3])
        return self.with_weights(x, RD, solver.step(x.b, J, x.r, b_prev), frame)

    def with_weights(self, x: HeldIdentityPoint, RD: Tensor, b: Tensor, frame) -> HeldIdentityPoint:
        """x with the blendshape weights b (k,) instead of x.b, R·D (3, 68, k) the rotated basis."""
        solver = self.expressions
        y = HeldIdentityPoint()
        y.R, y.T, y.c_t, y.Pd, y.c_exp = x.R, x.T, x.c_t, x.Pd, x.c_exp
        y.b = b
        y.d = solver.basis.w_exp(b) - self.mean
        y.RP = torch.addmv(x.RP.view(-1), RD.view(3 * N_LANDMARKS, -1), b - x.b).view(3, N_LANDMARKS)
        return self._finish(y, y.RP + y.T[:, None], frame)

    def result(self, x: HeldIdentityPoint, w_id: np.ndarray, source: str) -> FaceFit:
        """The :class:`FaceFit` of a solved point (``w_id`` as the float64 array the fit reports)."""
        w = x.d + self.mean
        bs = None
        if self.expressions is not None:
            bs = dict(zip(self.names, self.expressions.basis.full(x.b).tolist()))
        elif self.names is not None:
            bs = dict(zip(self.names, torch.mv(self.blend, w).clamp_(0.0, 1.0).tolist()))
        n = self.n
        # One conversion to float64 numpy for T, w_exp and the landmarks (each is a tensor op otherwise).
        out = torch.cat([x.T, w, x.C.T.reshape(-1)]).double().numpy()
        # ‖r‖² is rw² x the sum of squared pixel distances.
        rmse = math.sqrt(x.reproj / (self.energy.rw ** 2 * N_LANDMARKS))
        return FaceFit(rotation=rotation_to_axis_angle(x.R), translation=out[:3], w_id=w_id, w_exp=out[3:3 + n],
                       blendshapes=bs, rmse_px=rmse, landmarks_3d=out[3 + n:].reshape(N_LANDMARKS, 3), source=source)


class FaceTracker:
    """Tracks a face through a sequence: identity from a few keyframes, then held; each frame warm-starts.

    scikit-learn style: configuration in the constructor, :meth:`fit` learns ``w_id_`` from keyframes
    (or :meth:`hold_identity` takes a known one), :meth:`track` fits every frame (``rounds`` x
    ``tracking_iterations`` LM steps per block, starting from the previous frame's R, T, w_exp) through
    :class:`HeldIdentityProblem`, or through the generic block solvers with ``jacobian="autograd"``.

    Args:
        model: the face model.
        camera: the colour camera.
        config: weights and solver settings.
    """

    def __init__(self, model: BilinearFaceModel, camera: Camera, config: FitConfig | None = None):
        self.model = model
        self.camera = camera
        self.config = config or FitConfig()

    def fit(self, landmarks: Sequence, translation_priors: Sequence | None = None) -> "FaceTracker":
        """Learn the identity jointly over ``config.n_keyframes`` frames spread evenly over the sequence."""
        n = len(landmarks)
        if n == 0:
            raise InputError("landmarks", "empty sequence")
        k = min(self.config.n_keyframes, n)
        keys = np.unique(np.linspace(0, n - 1, k).round().astype(int))
        pri = [None] * n if translation_priors is None else list(translation_priors)
        fits = fit_frames(self.model, [landmarks[i] for i in keys], self.camera, [pri[i] for i in keys], self.config,
                          [f"frame {i}" for i in keys], lateral_prior=True)
        self.keyframes_ = keys
        return self.hold_identity(fits[0].w_id)

    def hold_identity(self, w_id) -> "FaceTracker":
        """Track with a known identity w_id (n_id,) (e.g. from an earlier session) instead of learning it."""
        w = torch.as_tensor(np.asarray(w_id, dtype=np.float32)).reshape(-1)
        if w.numel() != self.model.n_id or not bool(torch.isfinite(w).all()):
            raise InputError("w_id", f"need {self.model.n_id} finite identity weights, got {w.numel()}")
        self.w_id_ = w
        K = torch.as_tensor(self.camera.K, dtype=torch.float32)
        self._energy = FaceFitEnergy(self.model, K, self.config, tracking=True)
        self._exp_basis = self.model.landmark_exp_basis(self.w_id_)
        self._blendshapes = None
        active = _solved_channels(self.model, self.config)
        if active is not None:
            self._blendshapes = BlendshapeSolver(BlendshapeBasis(self.model, self.w_id_, active), self.config.expression)
        self._problem = HeldIdentityProblem(self._energy, self._exp_basis, self._blendshapes)
        self._w_id_np = self.w_id_.double().numpy()
        self._state: _FrameState | HeldIdentityPoint | None = None
        self._b_anchor: Tensor | None = None
        return self

    def reset(self) -> None:
        """Forget the previous frame (the next one starts cold, identity still held)."""
        self._state = None
        self._b_anchor = None

    def track_frame(self, landmarks, translation_prior=None, source: str = "frame", refit: bool = False) -> FaceFit:
        """Fit one frame with the identity held, warm-started from the previous frame.

        ``refit``: the same frame again (e.g. with a re-placed translation prior): warm-started from the
        last fit, while the expression solver's temporal term still ties it to the frame before.
        """
        if not hasattr(self, "w_id_"):
            raise RuntimeError("call fit() first (it learns the identity)")
        lm = _prepare(landmarks, self.camera, source)
        tg = None if translation_prior is None else _check_prior(translation_prior, source)
        cfg, m, e = self.config, self.model, self._energy
        if not refit:
            self._b_anchor = getattr(self._state, "b", None)
        if cfg.jacobian == "analytic":
            return self._track_frame_analytic(lm, tg, source)
        if self._blendshapes is not None:
            return self._track_frame_blendshapes_autograd(lm, tg, source)
        with torch.no_grad():  # forward-mode autograd (jacfwd) still works inside
            if self._state is None:
                pts = (self._exp_basis @ m.exp_mean).reshape(N_LANDMARKS, 3)
                T0 = tg.clone() if tg is not None else initial_translation(pts, lm, e.K)
                s = _FrameState(torch.eye(3), T0, m.exp_mean.clone(), lm, tg)
                rounds, iters = cfg.cold_start_rounds, cfg.iterations
            else:
                s = _FrameState(self._state.R, self._state.T, self._state.w_exp, lm, tg)
                rounds, iters = cfg.rounds, cfg.tracking_iterations
            for _ in range(rounds):
                pts = (self._exp_basis @ s.w_exp).reshape(N_LANDMARKS, 3)
                s.R, s.T = solve_pose(e, s.R, s.T, pts, lm, tg, iters)
                s.w_exp = solve_expression(e, s.R, s.T, self._exp_basis, s.w_exp, lm, iters)
            self._state = s
            return _result(m, e, self.w_id_, s, source, self._exp_basis)

    def _track_frame_analytic(self, lm: Tensor, tg: Tensor | None, source: str) -> FaceFit:
        """:meth:`track_frame` through :class:`HeldIdentityProblem` (same blocks and LM rule, fewer ops)."""
        cfg, prob = self.config, self._problem
        with torch.inference_mode():
            frame = prob.frame(lm, tg)
            prev = self._state
            if prev is None:
                pts = (self._exp_basis @ self.model.exp_mean).reshape(N_LANDMARKS, 3)
                T0 = tg.clone() if tg is not None else initial_translation(pts, lm, self._energy.K)
                if self._blendshapes is None:
                    x = prob.point(torch.eye(3), T0, self.model.exp_mean.clone(), frame)
                else:   # from the neutral face: all weights 0
                    x = prob.blendshape_point(torch.eye(3), T0, torch.zeros(self._blendshapes.basis.k), frame)
                rounds, iters = cfg.cold_start_rounds, cfg.iterations
            else:
                x = prob.moved_to(prev, frame)
                rounds, iters = cfg.rounds, cfg.tracking_iterations
            x = prob.solve(x, frame, rounds, iters, self._b_anchor)
            self._state = x
            return prob.result(x, self._w_id_np.copy(), source)

    def _track_frame_blendshapes_autograd(self, lm: Tensor, tg: Tensor | None, source: str) -> FaceFit:
        """The blendshape tracker with autograd Jacobians: the reference of :meth:`_track_frame_analytic`
        (same rounds: Huber weights at the current point, the (R, T) block by LM, one box-QP step of b)."""
        cfg, e, solver = self.config, self._energy, self._blendshapes
        basis = solver.basis
        energy_b = ExpressionEnergy(basis, e.K, cfg.expression, e.rw)
        n2 = 2 * N_LANDMARKS
        with torch.no_grad():
            prev = self._state
            if prev is None:
                b = torch.zeros(basis.k)
                pts = basis.X0.T
                R, T = torch.eye(3), (tg.clone() if tg is not None else initial_translation(pts, lm, e.K))
                rounds, iters, b_prev = cfg.cold_start_rounds, cfg.iterations, None
            else:
                R, T, b, b_prev = prev.R, prev.T, prev.b, self._b_anchor
                rounds, iters = cfg.rounds, cfg.tracking_iterations
            for _ in range(rounds):
                pts = (basis.X0 + torch.matmul(basis.D, b)).T
                w = huber_weights((project(pts @ R.T + T, e.K) - lm).norm(dim=1), cfg.expression.huber_px)
                sw = w.sqrt()[:, None]

                def residual(x, pts=pts, sw=sw):
                    r = (e.reprojection(x[0], x[1], pts, lm).view(N_LANDMARKS, 2) * sw).view(-1)
                    return torch.cat([r, e.translation_prior(x[1], tg)])

                (R, T), _ = levenberg_marquardt(lambda x: autograd_linearization(residual, _retract_pose, x, 6),
                                                lambda x: (r := residual(x)) @ r, (R, T), _retract_pose, iters,
                                                cfg.damping)
                res_b = lambda bb: energy_b.residuals(bb, R, T, lm, None, w)[:n2]  # noqa: E731
                J = torch.func.jacfwd(res_b)(b)
                # The fast path orders the residual u of the 68 points, then v: the QP does not care.
                b = solver.step(b, J, res_b(b), b_prev)
            self._state = s = _FrameState(R, T, basis.w_exp(b), lm, tg, b)
            fit = _result(self.model, e, self.w_id_, s, source, self._exp_basis)
            fit.blendshapes = dict(zip(basis.names, basis.full(b).tolist()))
            return fit

    def smooth(self, landmarks: Sequence, translation_priors: Sequence | None, fits: Sequence[FaceFit],
               linked: Sequence[bool] | None = None) -> list[FaceFit]:
        """The offline stage: the tracked ``fits`` of a take's frames refined together, their blendshape
        weights tied to the frames before *and* after (``expression.offline_smooth``), so the temporal
        term has no lag.

        ``config.expression.offline_rounds`` rounds of: Huber weights at each frame's point, one LM
        step of its (R, T) with the weights held, then one box QP over the whole take
        (:func:`hcap.face.expressions.solve_box_qp_chain`, each frame's Gauss–Newton quadratic plus the
        chain term).  ``linked`` (len(fits) − 1,): whether frame i + 1 follows frame i (False where the
        take breaks, e.g. lost frames; default all True).  Before that the identity is re-fitted over
        all the frames (``config.offline_identity_rounds`` times, each followed by those rounds), and
        the tracker then holds it (``w_id_``).  Without the blendshape solver, or with
        ``offline_smooth`` 0, the fits are returned as they are.
        """
        n = len(fits)
        xc = self.config.expression
        if self._blendshapes is None or xc.offline_smooth == 0 or n < 2:
            return list(fits)
        pri = [None] * n if translation_priors is None else list(translation_priors)
        link = np.ones(n - 1) if linked is None else np.asarray(linked, np.float64).reshape(-1)
        if len(landmarks) != n or len(pri) != n or link.shape != (n - 1,):
            raise ValueError(f"{n} fits need {n} landmarks and priors and {n - 1} links")
        solver = self._blendshapes
        idx = solver.basis.index.numpy()
        lms = [_prepare(lm, self.camera, f"frame {i}") for i, lm in enumerate(landmarks)]
        tgs = [None if tg is None else _check_prior(tg, f"frame {i}") for i, tg in enumerate(pri)]
        poses = [(rodrigues_fast(torch.as_tensor(f.rotation, dtype=torch.float32)),
                  torch.as_tensor(f.translation, dtype=torch.float32),
                  torch.tensor([f.blendshapes[solver.basis.names[j]] for j in idx], dtype=torch.float32)) for f in fits]
        with torch.inference_mode():
            for _ in range(max(1, self.config.offline_identity_rounds)):
                if self.config.offline_identity_rounds:
                    basis = self._blendshapes.basis
                    w = solve_identity(self._energy, [(R, T, basis.w_exp(b), lm) for (R, T, b), lm in zip(poses, lms)],
                                       self.w_id_, self.config.iterations)
                    self.hold_identity(w)
                prob = self._problem
                frames = [prob.frame(lm, tg) for lm, tg in zip(lms, tgs)]
                xs = [prob.blendshape_point(R, T, b, fr) for (R, T, b), fr in zip(poses, frames)]
                for _ in range(xc.offline_rounds):
                    xs = self._smooth_round(xs, frames, link * xc.offline_smooth)
                poses = [(x.R, x.T, x.b) for x in xs]
            return [prob.result(prob._residual(x, fr), self._w_id_np.copy(), f.source)
                    for x, fr, f in zip(xs, frames, fits)]

    def _smooth_round(self, xs: list[HeldIdentityPoint], frames: list, link: np.ndarray) -> list[HeldIdentityPoint]:
        """One round of :meth:`smooth` over the take's points ``xs`` (each frame's, in order)."""
        prob, solver, cfg = self._problem, self._blendshapes, self.config
        H, q, RDs, fws = [], [], [], []
        for i, (x, fr) in enumerate(zip(xs, frames)):
            fw = prob.reweighted(fr, x)
            pose = prob.pose_block(fw)
            x = levenberg_marquardt(pose[0], pose[1], prob._residual(x, fw), pose[2], cfg.tracking_iterations,
                                    cfg.damping)[0]
            J, RD = solver.jacobian(x.R, x.iz, x.xy, fw[3])
            Ht, qt = solver.quadratic(x.b, J, x.r)
            H.append(Ht)
            q.append(qt)
            RDs.append(RD)
            fws.append(fw)
            xs[i] = x
        B0 = np.stack([x.b.double().numpy() for x in xs])
        B = torch.from_numpy(solve_box_qp_chain(np.stack(H), np.stack(q), B0, link)).float()
        return [prob.with_weights(x, RD, b, fw) for x, RD, b, fw in zip(xs, RDs, B, fws)]

    def track(self, landmarks: Sequence, translation_priors: Sequence | None = None,
              offline: bool = False) -> list[FaceFit]:
        """Fit every frame in order (call :meth:`fit` first, or it is called on this sequence);
        ``offline``: then refine them together (:meth:`smooth`)."""
        if not hasattr(self, "w_id_"):
            self.fit(landmarks, translation_priors)
        self.reset()
        pri = [None] * len(landmarks) if translation_priors is None else list(translation_priors)
        fits = [self.track_frame(lm, tg, f"frame {i}") for i, (lm, tg) in enumerate(zip(landmarks, pri))]
        return self.smooth(landmarks, pri, fits) if offline else fits
