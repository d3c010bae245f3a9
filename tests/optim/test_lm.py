"""hcap.optim.lm: the shared Levenberg–Marquardt solves known problems, and with each fit's damping
rule and damped system it takes exactly the steps that fit's own loop took before it was shared
(the loops are written out here as they were: the face blocks, the body frame fit, the scan rig)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from hcap.optim.lm import (Damping, Linearization, clamped_diagonal_solve_step, levenberg_marquardt, lm_iteration,
                           lm_solve)


def _rosenbrock(x):
    return torch.stack([1 - x[0], 10 * (x[1] - x[0] ** 2)])


def _linearize(res):
    def lin(x):
        J = torch.func.jacfwd(res)(x)
        r = res(x)
        return Linearization(J.T @ J, J.T @ r, r @ r)
    return lin


def test_levenberg_marquardt_finds_the_rosenbrock_minimum():
    x0 = torch.tensor([-1.2, 1.0], dtype=torch.float64)
    x, c = levenberg_marquardt(_linearize(_rosenbrock), lambda x: _rosenbrock(x) @ _rosenbrock(x), x0,
                               lambda x, s: x + s, 200)
    # (it stops once a step's predicted decrease is below 1e-6 of the cost plus 1e-12)
    assert torch.allclose(x, torch.ones(2, dtype=torch.float64), atol=1e-6) and float(c) < 1e-12


def test_levenberg_marquardt_fits_an_exponential_decay_to_its_samples():
    t = torch.linspace(0, 4, 30, dtype=torch.float64)
    y = 2.5 * torch.exp(-1.3 * t) + 0.4
    res = lambda p: p[0] * torch.exp(-p[1] * t) + p[2] - y
    x, c = levenberg_marquardt(_linearize(res), lambda p: res(p) @ res(p), torch.tensor([1.0, 0.5, 0.0], dtype=torch.float64),
                               lambda x, s: x + s, 100)
    assert torch.allclose(x, torch.tensor([2.5, 1.3, 0.4], dtype=torch.float64), atol=1e-8)


def test_a_step_that_does_not_lower_the_cost_is_rejected_and_the_damping_raised():
    cost = lambda x: float(((x - 1.0) ** 2).sum())
    lin = Linearization(torch.eye(1, dtype=torch.float64), torch.tensor([-1.0], dtype=torch.float64), cost(torch.zeros(1)))
    away = lambda x, s: x - s                                   # a retraction that climbs: never accepted
    it = lm_iteration(lin, torch.zeros(1, dtype=torch.float64), 1e-3, cost, away)
    assert not it.accepted and float(it.x) == 0.0 and it.cost == lin.cost
    assert math.isclose(it.damping, 1e-3 * 10 ** 4) and it.tried_cost > lin.cost
    rule = Damping(after_accept=lambda m: m / 2, after_reject=lambda m: m * 3, tries=2)
    it = lm_iteration(lin, torch.zeros(1, dtype=torch.float64), 1.0, cost, lambda x, s: x + s, damping=rule)
    assert it.accepted and it.damping == 0.5 and it.cost < lin.cost


# -- each fit's loop as it was before the solver was shared -----------------------------------------------
def _old_face_lm(linearize, cost, x, retract, iterations, damping=1e-3):
    A, g, c = linearize(x)
    mu = damping
    for it in range(iterations):
        accepted = False
        for _try in range(4):
            H = torch.addcmul(1e-12 * torch.eye(A.shape[0], dtype=A.dtype), A,
                              torch.ones(A.shape[0], A.shape[0], dtype=A.dtype) + mu * torch.eye(A.shape[0], dtype=A.dtype))
            L, info = torch.linalg.cholesky_ex(H)
            if int(info):
                step = torch.linalg.lstsq(H, -g[:, None]).solution[:, 0]
            else:
                y = torch.linalg.solve_triangular(L, g[:, None], upper=False)
                step = torch.linalg.solve_triangular(L.mT, y, upper=True).view(-1).neg_()
            if -float(g @ step) <= 1e-6 * float(c) + 1e-12:
                break
            x_new = retract(x, step)
            c_new = cost(x_new)
            if c_new < c:
                x, c, accepted = x_new, c_new, True
                mu = max(mu * 0.1, 1e-7)
                break
            mu *= 10.0
        if not accepted:
            break
        if it + 1 < iterations:
            A, g, c = linearize(x)
    return x, c


def _problem(seed: int, dtype=torch.float32):
    """A small nonlinear least-squares problem (a warped linear one) with random data."""
    g = torch.Generator().manual_seed(seed)
    M = torch.randn(12, 4, generator=g, dtype=dtype)
    b = torch.randn(12, generator=g, dtype=dtype)
    res = lambda x: M @ x + 0.3 * torch.sin(3 * x).repeat(3) - b
    return res, torch.randn(4, generator=g, dtype=dtype)


@pytest.mark.parametrize("seed", range(5))
def test_the_face_blocks_loop_takes_the_same_steps(seed):
    res, x0 = _problem(seed)
    cost = lambda x: res(x) @ res(x)
    new = levenberg_marquardt(_linearize(res), cost, x0, lambda x, s: x + s, 6, 1e-3)
    old = _old_face_lm(_linearize(res), cost, x0, lambda x, s: x + s, 6, 1e-3)
    assert torch.equal(new[0], old[0]) and torch.equal(new[1], old[1])


@pytest.mark.parametrize("seed", range(5))
def test_the_body_frame_fits_iteration_takes_the_same_steps(seed):
    from hcap.body.track.frame_fit import FRAME_DAMPING

    res, x0 = _problem(seed)
    cost = lambda x: float(res(x).square().sum())
    free = torch.tensor([0, 2, 3])
    lam_new = lam_old = 1e-3
    q_new = q_old = x0.clone()
    for _ in range(6):
        # the frame fit's iteration as it was: up to 4 tries, a third down (1e-6) / tenfold up (1e4)
        J = torch.func.jacfwd(lambda f: res(torch.index_put(q_old, (free,), f)))(q_old[free])
        r = res(q_old)
        H, g, e0 = J.T @ J, J.T @ r, float(r.square().sum())
        for _try in range(4):
            q_try = q_old.clone()
            q_try.index_add_(0, free, lm_solve(H, g, lam_old))
            e1 = cost(q_try)
            if e1 <= e0:
                q_old, lam_old, e_old = q_try, max(lam_old / 3, 1e-6), e1
                break
            lam_old = min(lam_old * 10, 1e4)
        else:
            e_old = e0
        J = torch.func.jacfwd(lambda f: res(torch.index_put(q_new, (free,), f)))(q_new[free])
        r = res(q_new)

        def step_free(q, s):
            q = q.clone()
            q.index_add_(0, free, s)
            return q
        q_new, e_new, lam_new, _, _ = lm_iteration(Linearization(J.T @ J, J.T @ r, float(r.square().sum())), q_new,
                                                   lam_new, cost, step_free, lm_solve, FRAME_DAMPING,
                                                   stop_when_converged=False)
        assert torch.equal(q_new, q_old) and e_new == e_old and lam_new == lam_old


@pytest.mark.parametrize("seed", range(5))
def test_the_scan_rigs_step_is_the_same(seed):
    from hcap.body.scan_rig import SCAN_DAMPING

    res, x0 = _problem(seed, torch.float64)
    cost = lambda x: float(res(x).pow(2).sum())
    lam_new = lam_old = 1e-3
    th_new = th_old = x0.clone()
    for _ in range(8):
        # the rig's step as it was: one try, a third down (1e-6) / fourfold up (1e4)
        r = res(th_old)
        J = torch.func.jacfwd(res)(th_old)
        A = J.T @ J
        A = A + lam_old * torch.diag(torch.diagonal(A).clamp_min(1e-9))
        new = th_old - torch.linalg.solve(A, J.T @ r)
        c0, c1 = float(r.pow(2).sum()), cost(new)
        if c1 < c0:
            th_old, lam_old = new, max(lam_old / 3, 1e-6)
        else:
            lam_old = min(lam_old * 4, 1e4)
        r = res(th_new)
        J = torch.func.jacfwd(res)(th_new)
        lin = Linearization(J.T @ J, J.T @ r, float(r.pow(2).sum()))
        step = lm_iteration(lin, th_new, lam_new, cost, lambda x, s: x + s, clamped_diagonal_solve_step, SCAN_DAMPING,
                            stop_when_converged=False)
        th_new, lam_new = step.x, step.damping
        assert torch.equal(th_new, th_old) and lam_new == lam_old and (lin.cost, step.tried_cost) == (c0, c1)


def test_the_damped_systems_solve_their_equations():
    rng = np.random.default_rng(0)
    J = torch.from_numpy(rng.normal(size=(20, 5)))
    r = torch.from_numpy(rng.normal(size=20))
    A, g = J.T @ J, J.T @ r
    want = -torch.linalg.solve(A + 0.1 * torch.diag(torch.diagonal(A)), g)
    assert torch.allclose(clamped_diagonal_solve_step(A, g, 0.1), want, atol=1e-12)
    eps = 1e-6 * (1.0 + torch.diagonal(A).mean())
    assert torch.allclose(lm_solve(A, g, 0.1), -torch.linalg.solve(A + torch.diag(0.1 * torch.diagonal(A) + eps), g),
                          atol=1e-12)
