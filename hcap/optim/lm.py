"""Levenberg–Marquardt: the one damped Gauss–Newton solver of hcap's fits.

A fit hands the solver its normal equations at the current point (:class:`Linearization`: ``A = JᵀJ``
(n, n), ``g = Jᵀr`` (n,), the cost ``‖r‖²``), how to apply an increment (``retract(x, s)``: ``x + s``
for vectors, ``exp(s)·R`` for a rotation) and how to evaluate the cost; the solver proposes
``s = −(A + μ D)⁻¹ g`` and keeps it when the cost drops.  What differs between fits is explicit:

* the damped system (``solve(A, g, μ) -> s``): :func:`cholesky_solve_step` (the face fit: ``D = diag(A)``
  plus 1e-12 I, Cholesky), or the caller's own (the body frame fit keeps directions no term sees
  finite by a small multiple of I, solved in float64; the scan rig clamps ``diag(A)``);
* the damping rule (:class:`Damping`): how μ moves after an accepted or a rejected step, how many
  tries a linearisation gets, whether an equal cost is accepted;
* the loop around it: :func:`levenberg_marquardt` relinearises after each accepted step and stops when
  none is (a problem with fixed data, as the face blocks); fits whose correspondences change every
  iteration (the body's ICP, the scan rig) run their own loop around :func:`lm_iteration`.
"""

from __future__ import annotations

import functools
from typing import Callable, NamedTuple

import torch
from torch import Tensor


class Linearization(NamedTuple):
    """Normal equations of a block at a point: A = JᵀJ (n, n), g = Jᵀr (n,), and the cost ‖r‖²."""

    A: Tensor
    g: Tensor
    cost: Tensor


def _tenfold_down(mu: float) -> float:
    return max(mu * 0.1, 1e-7)


def _tenfold_up(mu: float) -> float:
    return mu * 10.0


class Damping(NamedTuple):
    """How the damping μ moves: ``after_accept(μ)`` after a step that lowered the cost (or kept it
    equal, with ``accept_equal``), ``after_reject(μ)`` after one that did not; ``tries`` steps per
    linearisation at most.  The default is the face fit's: tenfold down (to 1e-7) and up, 4 tries."""

    after_accept: Callable[[float], float] = _tenfold_down
    after_reject: Callable[[float], float] = _tenfold_up
    tries: int = 4
    accept_equal: bool = False


class LMIteration(NamedTuple):
    """What one linearisation's tries gave: the point and its cost (the same as before when no step
    was accepted), the damping after them, whether a step was accepted, and the cost of the last
    step tried (``nan`` when none was)."""

    x: object
    cost: object
    damping: float
    accepted: bool
    tried_cost: float


def cholesky_solve_step(A: Tensor, g: Tensor, mu: float) -> Tensor:
    """The step ``−(A + μ diag(A) + 1e-12 I)⁻¹ g`` (n,) by Cholesky (a general solve should the damped
    matrix not be positive definite) for A (n, n), g (n,).

    Example:
        >>> cholesky_solve_step(torch.eye(2), torch.tensor([1.0, -2.0]), 0.0).tolist()
        [-1.0, 2.0]
    """
    # H = A + μ·diag(A) + 1e-12·I in one op (A ∘ (1 + μI) + 1e-12·I); the face fit runs this ~6 times a
    # tracked frame, where each extra tensor op is a measurable part of the 1 ms budget.
    H = torch.addcmul(_eps_eye(A.shape[0], A.dtype), A, _damping_mask(A.shape[0], mu, A.dtype))
    L, info = torch.linalg.cholesky_ex(H)
    if int(info):   # not positive definite (should not happen with μ > 0): fall back to a general solve
        return torch.linalg.lstsq(H, -g[:, None]).solution[:, 0]
    # two triangular solves: cholesky_solve's own error check costs as much as they do
    y = torch.linalg.solve_triangular(L, g[:, None], upper=False)
    return torch.linalg.solve_triangular(L.mT, y, upper=True).view(-1).neg_()


def lm_step(J: Tensor, r: Tensor, damping: float) -> Tensor:
    """The Levenberg–Marquardt step ``δ = −(JᵀJ + λ diag(JᵀJ) + εI)⁻¹ Jᵀ r`` (D,) for J (R, D), r (R,).

    Example:
        >>> J = torch.eye(2); r = torch.tensor([1.0, -2.0])
        >>> lm_step(J, r, 0.0).round(decimals=4).tolist()
        [-1.0, 2.0]
    """
    return lm_solve(J.T @ J, J.T @ r, damping)


def lm_solve(H: Tensor, g: Tensor, damping: float) -> Tensor:
    """:func:`lm_step` from the normal equations ``H = JᵀJ`` (D, D) and ``g = Jᵀr`` (D,), solved in
    float64 and returned in H's dtype (the body frame fit's damped system)."""
    diag = torch.diagonal(H)
    # The epsilon keeps directions no term sees (an unseen finger) from blowing up.
    A = H + torch.diag(damping * diag + 1e-6 * (1.0 + diag.mean()))
    return -torch.linalg.solve(A.double(), g.double()).to(H.dtype)


def clamped_diagonal_solve_step(A: Tensor, g: Tensor, damping: float) -> Tensor:
    """The step ``−(A + λ max(diag(A), 1e-9))⁻¹ g`` (n,) for A (n, n), g (n,) (the scan rig's damped system).

    Example:
        >>> clamped_diagonal_solve_step(torch.eye(2, dtype=torch.float64), torch.tensor([1.0, -2.0], dtype=torch.float64), 1.0).tolist()
        [-0.5, 1.0]
    """
    return -torch.linalg.solve(A + damping * torch.diag(torch.diagonal(A).clamp_min(1e-9)), g)


def _converged(g: Tensor, step: Tensor, cost) -> bool:
    """Whether the predicted decrease of the linearised cost, −2gᵀs − sᵀAs ≥ −gᵀs, is below float32
    resolution of the cost: trying the step would only be rejected."""
    return -float(g @ step) <= 1e-6 * float(cost) + 1e-12


def lm_iteration(lin: Linearization, x, mu: float, cost: Callable, retract: Callable,
                 solve: Callable = cholesky_solve_step, damping: Damping = Damping(),
                 stop_when_converged: bool = True) -> LMIteration:
    """Up to ``damping.tries`` damped steps from ``x`` with the normal equations ``lin`` at ``x``: the
    first that lowers ``cost`` is taken; μ moves by ``damping`` after each.  ``stop_when_converged``
    gives up (no step accepted) as soon as the step's predicted decrease is below the cost's
    resolution.

    Example:
        >>> f = lambda x: ((x - 3.0) ** 2).sum()                       # minimum at 3
        >>> lin = Linearization(torch.eye(1), torch.tensor([-3.0]), f(torch.zeros(1)))
        >>> it = lm_iteration(lin, torch.zeros(1), 0.0, f, lambda x, s: x + s)
        >>> it.x.tolist(), it.accepted
        ([3.0], True)
    """
    A, g, c = lin
    tried = float("nan")
    for _try in range(damping.tries):
        step = solve(A, g, mu)
        if stop_when_converged and _converged(g, step, c):
            break
        x_new = retract(x, step)
        c_new = cost(x_new)
        tried = c_new
        if c_new < c or (damping.accept_equal and c_new <= c):
            return LMIteration(x_new, c_new, damping.after_accept(mu), True, tried)
        mu = damping.after_reject(mu)
    return LMIteration(x, c, mu, False, tried)


def levenberg_marquardt(linearize: Callable, cost: Callable, x, retract: Callable, iterations: int,
                        damping: float = 1e-3, solve: Callable = cholesky_solve_step,
                        rule: Damping = Damping()):
    """Minimise a sum of squares by Levenberg–Marquardt; returns (x, cost).

    ``linearize(x)`` gives the normal equations (:class:`Linearization`) of the increment s at s = 0,
    ``cost(x)`` the energy, ``retract(x, s)`` applies an increment (x + s for vectors, exp(s)·R for a
    rotation); ``damping`` is the initial μ.  Each iteration is :func:`lm_iteration` (by default: a
    step that does not lower the cost is rejected and μ raised tenfold, at most 4 tries; an accepted
    one lowers μ tenfold); the loop stops after ``iterations`` or when no step is accepted.

    Example (Rosenbrock's function as residuals (1 − a, 10 (b − a²)), minimum at (1, 1)):
        >>> res = lambda x: torch.stack([1 - x[0], 10 * (x[1] - x[0] ** 2)])
        >>> def linearize(x):
        ...     J = torch.func.jacfwd(res)(x); r = res(x)
        ...     return Linearization(J.T @ J, J.T @ r, r @ r)
        >>> x, c = levenberg_marquardt(linearize, lambda x: res(x) @ res(x), torch.tensor([-1.2, 1.0], dtype=torch.float64),
        ...                            lambda x, s: x + s, 100)
        >>> x.round(decimals=6).tolist(), float(c) < 1e-12
        ([1.0, 1.0], True)
    """
    A, g, c = linearize(x)
    mu = damping
    for it in range(iterations):
        x, c, mu, accepted, _ = lm_iteration(Linearization(A, g, c), x, mu, cost, retract, solve, rule)
        if not accepted:
            break  # converged (or no descent within the tries)
        if it + 1 < iterations:
            A, g, c = linearize(x)
    return x, c


@functools.lru_cache(maxsize=64)
def _damping_mask(n: int, mu: float, dtype: torch.dtype) -> Tensor:
    """(n, n) ones with 1 + μ on the diagonal: A ∘ mask = A + μ·diag(A) (cached: μ takes few values)."""
    return torch.ones(n, n, dtype=dtype) + mu * torch.eye(n, dtype=dtype)


@functools.lru_cache(maxsize=16)
def _eps_eye(n: int, dtype: torch.dtype) -> Tensor:
    """1e-12·I (n, n): keeps H positive definite when a diagonal entry of A is exactly 0."""
    return 1e-12 * torch.eye(n, dtype=dtype)
