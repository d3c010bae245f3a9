"""The pose prior: a Gaussian of joint angles with Ledoit–Wolf shrinkage, and its Mahalanobis energy.

The prior covers the local joint rotations (axis-angle) of joints 1..J−1: the root's translation and
rotation are where the person stands and faces, not a pose, and stay out of it.  Its covariance is
shrunk towards a multiple of the identity (Ledoit and Wolf 2004) because mocap frames are many but
strongly correlated, and several joints hardly move in the data (the shrinkage keeps the precision
finite there).

:class:`GaussianPosePrior` is the estimator (``fit`` on angle vectors, config in the constructor);
:class:`PosePrior` is the ``nn.Module`` energy the tracker uses, with :meth:`PosePrior.residuals` (whitened
residuals for Gauss–Newton, their squares summing to the squared Mahalanobis distance).

Example:
    >>> rng = np.random.default_rng(0)
    >>> X = rng.normal(size=(500, 6)) * [1, 2, 3, 1, 1, 1]
    >>> prior = GaussianPosePrior().fit(X)
    >>> bool(prior.shrinkage_ < 0.1), prior.mean_.shape
    (True, (6,))
"""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from hcap.body.bvh import read_bvh
from hcap.body.model import SkinnedBody
from hcap.body.retarget import retarget_to_body
from hcap.errors import InputError
from hcap.io.arrays import read_npz
from hcap.io.atomic import save_npz_atomic

log = logging.getLogger(__name__)

PRIOR_FORMAT = "hcap.pose_prior"


def default_prior_path() -> Path:
    """Path of the shipped CMU prior (built by ``scripts/build_pose_prior.py``)."""
    return Path(__file__).resolve().parent.parent / "assets" / "pose_prior_cmu.npz"


def ledoit_wolf(X: np.ndarray) -> tuple[np.ndarray, float]:
    """Ledoit–Wolf shrunk covariance of samples ``X`` (N, D): ``(1 − s)·S + s·(tr S / D)·I``.

    Returns the covariance (D, D) and the shrinkage ``s`` in [0, 1] (the closed-form estimate of
    Ledoit and Wolf 2004, as in scikit-learn's ``LedoitWolf``).
    """
    X = np.asarray(X, dtype=np.float64)
    n, p = X.shape
    Xc = X - X.mean(0)
    S = Xc.T @ Xc / n
    mu = np.trace(S) / p
    X2 = Xc**2
    beta_ = np.sum(X2.T @ X2)
    delta_ = np.sum(S**2)  # = sum((Xc^T Xc)^2) / n^2
    beta = (beta_ / n - delta_) / (p * n)
    delta = (delta_ - 2.0 * mu * np.trace(S) + p * mu**2) / p
    beta = min(beta, delta)
    s = 0.0 if beta == 0 else float(beta / delta)
    cov = (1.0 - s) * S
    cov[np.diag_indices(p)] += s * mu
    return cov, s


class GaussianPosePrior:
    """Gaussian of joint-angle vectors with shrinkage.

    Args:
        shrinkage: ``"ledoit-wolf"`` for the closed-form estimate, or a fixed value in [0, 1].
        min_variance: floor (rad²) added to the diagonal so no direction is infinitely stiff; 1e-4 rad²
            is a 0.6° standard deviation, below any joint's tracking accuracy.
    """

    def __init__(self, shrinkage: str | float = "ledoit-wolf", min_variance: float = 1e-4):
        self.shrinkage = shrinkage
        self.min_variance = min_variance

    def fit(self, X: np.ndarray, observed: np.ndarray | None = None) -> "GaussianPosePrior":
        """Fit to samples ``X`` (N, D), N >= 2.

        Args:
            observed: optional (N, D) bool, False where a sample does not observe a dimension (a clip
                whose skeleton lacks that joint: retargeting leaves it at rest, which is no evidence
                of the pose).  Dimensions observed by every sample get the full shrunk covariance; the
                others an independent variance from the samples that observe them (at least the
                full block's mean variance, so a joint seen in few clips is not held stiff).
        """
        X = np.asarray(X, dtype=np.float64)
        if X.ndim != 2 or X.shape[0] < 2:
            raise ValueError(f"X must be (N, D) with N >= 2, got {X.shape}")
        if not np.all(np.isfinite(X)):
            raise ValueError("X contains NaN or infinity")
        obs = np.ones(X.shape, dtype=bool) if observed is None else np.asarray(observed, dtype=bool)
        if obs.shape != X.shape:
            raise ValueError(f"observed must be {X.shape}, got {obs.shape}")
        full = obs.all(0)
        if full.sum() == 0:
            raise ValueError("no dimension is observed by every sample")
        Xf = X[:, full]
        if self.shrinkage == "ledoit-wolf":
            cov_f, s = ledoit_wolf(Xf)
        else:
            s = float(self.shrinkage)
            if not 0 <= s <= 1:
                raise ValueError(f"shrinkage must be 'ledoit-wolf' or in [0, 1], got {self.shrinkage}")
            Xc = Xf - Xf.mean(0)
            S = Xc.T @ Xc / len(Xf)
            cov_f = (1 - s) * S + s * np.trace(S) / S.shape[0] * np.eye(S.shape[0])
        D = X.shape[1]
        mean = np.zeros(D)
        cov = np.zeros((D, D))
        mean[full] = Xf.mean(0)
        cov[np.ix_(full, full)] = cov_f
        floor = float(np.trace(cov_f) / cov_f.shape[0])
        for d in np.nonzero(~full)[0]:
            x = X[obs[:, d], d]
            if len(x) >= 2:
                mean[d] = x.mean()
                cov[d, d] = max(x.var(), floor)
            else:
                cov[d, d] = floor
        cov = cov + self.min_variance * np.eye(D)
        self.mean_ = mean
        self.covariance_ = cov
        self.precision_ = np.linalg.inv(cov)
        self.shrinkage_ = s
        self.num_samples_ = int(X.shape[0])
        self.fully_observed_ = full
        return self

    def mahalanobis_sq(self, X: np.ndarray) -> np.ndarray:
        """Squared Mahalanobis distances (N,) of samples (N, D)."""
        d = np.asarray(X, dtype=np.float64) - self.mean_
        return np.einsum("ni,ij,nj->n", d, self.precision_, d)

    def score_samples(self, X: np.ndarray) -> np.ndarray:
        """Log-density (N,) of samples under the Gaussian."""
        D = self.mean_.shape[0]
        _, logdet = np.linalg.slogdet(self.covariance_)
        return -0.5 * (self.mahalanobis_sq(X) + logdet + D * np.log(2 * np.pi))


def mahalanobis_sq(x: torch.Tensor, mean: torch.Tensor, precision_cholesky: torch.Tensor) -> torch.Tensor:
    """Squared Mahalanobis distance (B,) of ``x`` (B, D) for precision ``P = L Lᵀ`` (``L`` (D, D)).

    Example:
        >>> mahalanobis_sq(torch.tensor([[2.0, 0.0]]), torch.zeros(2), torch.eye(2) * 0.5).tolist()
        [1.0]
    """
    r = (x - mean) @ precision_cholesky
    return (r * r).sum(-1)


class PosePrior(nn.Module):
    """E_prior: the squared Mahalanobis distance of a pose's joint angles to the prior.

    Args:
        mean: (D,) mean of the angle vector of joints ``first_joint..J−1`` (D = 3·(J − first_joint)).
        precision: (D, D) inverse covariance.
        joint_names: the joints the angles belong to (checked against a body with :meth:`check_body`).
        first_joint: index of the first joint covered (1: all but the root).

    ``forward(q)`` takes full pose vectors (B, 3 + 3J) and returns (B,) energies.

    Example:
        >>> prior = PosePrior.load("default")
        >>> from hcap.body import SkinnedBody
        >>> body = SkinnedBody.load("default")
        >>> prior.check_body(body)
        >>> e_mean = prior(prior.mean_pose(body.num_joints))
        >>> bool(e_mean.abs().max() < 1e-6), bool(prior(body.zero_pose()).item() > 0)
        (True, True)
    """

    mean: torch.Tensor
    precision_cholesky: torch.Tensor

    def __init__(self, mean, precision, joint_names: Sequence[str], first_joint: int = 1,
                 source: str | os.PathLike = "<prior>"):
        super().__init__()
        mean = np.asarray(mean, dtype=np.float64)
        precision = np.asarray(precision, dtype=np.float64)
        D = mean.shape[0]
        if mean.ndim != 1 or precision.shape != (D, D):
            raise InputError(source, f"prior mean (D,) and precision (D, D) disagree: {mean.shape}, {precision.shape}")
        if D != 3 * (len(joint_names) - first_joint):
            raise InputError(source, f"prior has {D} dimensions for {len(joint_names)} joints from joint {first_joint}")
        try:
            L = np.linalg.cholesky((precision + precision.T) / 2)
        except np.linalg.LinAlgError:
            raise InputError(source, "prior precision is not positive definite") from None
        self.joint_names = list(joint_names)
        self.first_joint = int(first_joint)
        self.register_buffer("mean", torch.from_numpy(mean).float())
        self.register_buffer("precision_cholesky", torch.from_numpy(L).float())

    @classmethod
    def load(cls, which: str | os.PathLike = "default") -> "PosePrior":
        """Load ``"default"`` (the shipped CMU prior) or a prior ``.npz``."""
        path = default_prior_path() if str(which) == "default" else Path(which)
        d = read_prior_npz(path)
        return cls(d["mean"], d["precision"], [str(n) for n in d["joint_names"]], int(d["first_joint"]), path)

    @property
    def dim(self) -> int:
        return int(self.mean.shape[0])

    def check_body(self, body) -> None:
        """Raise InputError unless the prior's joints are the body's."""
        if list(body.joint_names) != self.joint_names:
            raise InputError("prior", "the prior was fitted on a skeleton with other joints than this body's")

    def angles(self, q: torch.Tensor) -> torch.Tensor:
        """The prior's part (B, D) of pose vectors (B, 3 + 3J)."""
        start = 3 + 3 * self.first_joint
        if q.ndim != 2 or q.shape[1] != start + self.dim:
            raise ValueError(f"q must be (B, {start + self.dim}), got {tuple(q.shape)}")
        return q[:, start:]

    def residuals(self, q: torch.Tensor) -> torch.Tensor:
        """Whitened residuals (B, D): ``Lᵀ (x − μ)``; their squares sum to the energy."""
        return (self.angles(q) - self.mean.to(q.dtype)) @ self.precision_cholesky.to(q.dtype)

    def forward(self, q: torch.Tensor) -> torch.Tensor:
        r = self.residuals(q)
        return (r * r).sum(-1)

    def mean_pose(self, num_joints: int, batch: int = 1) -> torch.Tensor:
        """Pose vectors (B, 3 + 3J) at the prior's mean (root at rest)."""
        q = torch.zeros(batch, 3 + 3 * num_joints, dtype=self.mean.dtype)
        q[:, 3 + 3 * self.first_joint:] = self.mean
        return q


def read_prior_npz(path: str | os.PathLike) -> dict[str, np.ndarray]:
    return read_npz(path, "a pose prior", required=("mean", "precision", "joint_names", "first_joint"))


def save_prior(path: str | os.PathLike, prior: GaussianPosePrior, joint_names: Sequence[str], first_joint: int = 1,
               **extra: np.ndarray) -> None:
    """Write a fitted prior as ``.npz`` (mean, covariance, precision, joint names, shrinkage, extras)."""
    save_npz_atomic(path, format=np.array(PRIOR_FORMAT), mean=prior.mean_, covariance=prior.covariance_,
                    precision=prior.precision_, joint_names=np.array(list(joint_names)), first_joint=np.array(first_joint),
                    shrinkage=np.array(prior.shrinkage_), num_samples=np.array(prior.num_samples_), **extra)


def clip_angles(bvh_path: str | os.PathLike, body, fps: float = 30.0, joint_map: dict[str, str] | None = None,
                first_joint: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Joint-angle vectors (F, 3·(J − first_joint)) of a BVH clip retargeted onto ``body``, at ``fps``,
    and which of those dimensions the clip observes (D,): False for body joints the map leaves out or
    that never move in the clip."""
    bvh = read_bvh(bvh_path)
    step = max(1, int(round(bvh.fps / fps)))
    r = retarget_to_body(bvh.frames(0, None, step), body, joint_map)
    X = r.q[:, 3 + 3 * first_joint:]
    # A joint the clip leaves out, or never moves (the DAZ conversions hold the fingers still), says
    # nothing about how that joint moves.
    seen = np.repeat([n in r.joint_map for n in body.joint_names[first_joint:]], 3)
    if len(X) > 1:
        moves = X.reshape(len(X), -1, 3).std(0).max(1) > 1e-6
        seen &= np.repeat(moves, 3)
    return X, seen


def glitch_frames(X: np.ndarray, max_angle_deg: float = 150.0) -> np.ndarray:
    """(F,) True for frames of angle vectors (F, 3K) with a joint turned more than ``max_angle_deg``
    from its rest relative to its parent: no joint bends that far, so it is a glitch of the capture
    (the DAZ conversions turn a head backwards or flip a foot for stretches of frames)."""
    ang = np.linalg.norm(np.asarray(X).reshape(len(X), -1, 3), axis=2)
    return (ang > np.radians(max_angle_deg)).any(1)


def training_angles(paths: Sequence[str | os.PathLike], body, fps: float = 30.0,
                    max_angle_deg: float = 150.0) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per clip, the joint-angle vectors (F, 3K) retargeted onto ``body`` (a SkinnedBody) at ``fps``
    and which of them the clip observes (F, 3K) bool, glitch frames (:func:`glitch_frames`) left out:
    what a prior is fitted on."""
    out = []
    for p in tqdm(list(paths), desc="retarget", unit="clip", disable=None):
        X, obs = clip_angles(p, body, fps)
        if len(X) == 0:
            raise InputError(p, "the BVH has no frames")
        bad = glitch_frames(X, max_angle_deg)
        if bad.any():
            log.info("%s: %d of %d frames left out (a joint turned over %g degrees)", p, bad.sum(), len(X), max_angle_deg)
        X = X[~bad]
        out.append((X, np.broadcast_to(obs, X.shape)))
    return out


def fit_prior_from_bvh(paths: Sequence[str | os.PathLike], body="default", fps: float = 30.0,
                       estimator: GaussianPosePrior | None = None, max_angle_deg: float = 150.0) -> "PriorFit":
    """Retarget clips onto the body and fit the prior (see :class:`PriorFit`).

    Frames with a joint turned more than ``max_angle_deg`` (:func:`glitch_frames`) are left out.
    """
    body = SkinnedBody.load(body) if isinstance(body, (str, os.PathLike)) else body
    if not paths:
        raise InputError("BVH_PATHS", "no clips given")
    parts = training_angles(paths, body, fps, max_angle_deg)
    X = np.concatenate([x for x, _ in parts])
    if len(X) < 2:
        raise InputError(paths[0], "need at least 2 frames to fit a prior")
    est = (estimator or GaussianPosePrior()).fit(X, np.concatenate([o for _, o in parts]))
    log.info("prior: %d frames from %d clips, shrinkage %.4f", len(X), len(parts), est.shrinkage_)
    return PriorFit(est, list(body.joint_names), [str(p) for p in paths])


class PriorFit:
    """A fitted prior with the body's joint names and the clips it came from; ``save`` writes the npz."""

    def __init__(self, estimator: GaussianPosePrior, joint_names: list[str], clips: list[str], first_joint: int = 1):
        self.estimator = estimator
        self.joint_names = joint_names
        self.clips = clips
        self.first_joint = first_joint

    @property
    def mean(self) -> np.ndarray:
        return self.estimator.mean_

    @property
    def num_samples(self) -> int:
        return self.estimator.num_samples_

    def save(self, path: str | os.PathLike, **extra: np.ndarray) -> None:
        save_prior(path, self.estimator, self.joint_names, self.first_joint,
                   clips=np.array([Path(c).name for c in self.clips]), **extra)

    def module(self) -> PosePrior:
        return PosePrior(self.estimator.mean_, self.estimator.precision_, self.joint_names, self.first_joint)
