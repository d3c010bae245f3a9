"""Posing the body fast and its skinning Jacobian in closed form: forward kinematics by pointer
doubling, linear blend skinning as one (sparse) product, and :class:`SkinningJacobian`, the posed
vertices' derivatives by the product rule over the kinematic tree (tested against ``torch.func``)."""

from __future__ import annotations

import math
import warnings

import numpy as np
import torch

from hcap.body.lbs import skinning_transforms, split_pose
from hcap.so3 import axis_angle_to_matrix, so3_left_jacobian


def forward_kinematics_by_doubling(rotations: torch.Tensor, rest_joints: torch.Tensor, parents: torch.Tensor,
                                   root_translation: torch.Tensor) -> torch.Tensor:
    """:func:`hcap.body.lbs.forward_kinematics` by pointer doubling: the same transforms (B, J, 4, 4).

    Each joint's local transform is composed with its ancestor's ``2^k`` levels up, for
    ``k = 0, 1, ...``: after ``ceil(log2(depth + 1))`` rounds (4 for a 31-joint body, against 30
    sequential products or ~10 levels) every joint holds its global transform.  A handful of batched
    products instead of a Python loop: on a small skeleton dispatch, not arithmetic, is the cost,
    also under ``torch.func.jacfwd``.

    Example:
        >>> R = torch.eye(3).expand(1, 3, 3, 3); rest = torch.tensor([[0.0, 0, 0], [0, 1, 0], [0, 2, 0]])
        >>> G = forward_kinematics_by_doubling(R, rest, torch.tensor([-1, 0, 1]), torch.tensor([[1.0, 0, 0]]))
        >>> G[0, :, :3, 3].tolist()
        [[1.0, 0.0, 0.0], [1.0, 1.0, 0.0], [1.0, 2.0, 0.0]]
    """
    B, J = rotations.shape[:2]
    ancestors = _doubling_plan(tuple(int(p) for p in parents.tolist()))
    rest = rest_joints.to(rotations.dtype)
    par = ancestors[0][:J]
    offsets = rest - torch.where((par < J)[:, None], rest[par.clamp(max=J - 1)], torch.zeros_like(rest))
    t = offsets.expand(B, J, 3).clone()
    t[:, 0] = t[:, 0] + root_translation
    bottom = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=rotations.dtype).expand(B, J, 1, 4)
    local = torch.cat([torch.cat([rotations, t[..., None]], -1), bottom], -2)
    # Slot J is the identity: the "ancestor" of the root and beyond.
    P = torch.cat([local, torch.eye(4, dtype=rotations.dtype).expand(B, 1, 4, 4)], 1)
    for anc in ancestors:
        P = P.index_select(1, anc) @ P   # (index_select: the same gather as P[:, anc], ~3x faster)
    return P[:, :J]


def _doubling_plan(par: tuple) -> list[torch.Tensor]:
    """The ancestor ``2^k`` levels up of every joint (J + 1,) for each round (cached); J = none."""
    if par not in _PLAN_CACHE:
        J = len(par)
        anc = torch.tensor([p if p >= 0 else J for p in par] + [J])
        depth = [0] * J
        for j in range(1, J):
            depth[j] = depth[par[j]] + 1
        rounds = []
        for _ in range(max(1, math.ceil(math.log2(max(depth) + 1)))):
            rounds.append(anc)
            anc = anc[anc]
        _PLAN_CACHE[par] = rounds
    return _PLAN_CACHE[par]


_PLAN_CACHE: dict = {}


def pose_transforms(body, Q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Axis-angles (B, J, 3), local rotations (B, J, 3, 3), global transforms (B, J, 4, 4) and
    skinning transforms (B, J, 3, 4) of ``body`` at poses Q (B, D): what posing by
    :func:`skinning_design_matrix` needs, for one pose or many."""
    t, aa = split_pose(Q, body.num_joints)
    R = axis_angle_to_matrix(aa)
    G = forward_kinematics_by_doubling(R, body.rest_joints, body.parents, t)
    return aa, R, G, skinning_transforms(G, body.rest_joints)[..., :3, :]


def skinning_design_matrix(skin_weights: torch.Tensor, rest_vertices: torch.Tensor) -> torch.Tensor:
    """The (V, 4J) matrix ``Φ`` with ``posed = Φ @ A_flat`` for skin weights (V, J) and rest vertices
    (V, 3), where ``A_flat`` (4J, 3) stacks the transposed (3, 4) skinning transforms of all joints:
    linear blend skinning as one GEMM (also under ``jacfwd``) instead of a per-vertex blend of 4x4s.

    Example:
        >>> skinning_design_matrix(torch.ones(1, 1), torch.tensor([[1.0, 2.0, 3.0]])).tolist()
        [[1.0, 2.0, 3.0, 1.0]]
    """
    w = skin_weights.float()
    vh = torch.cat([rest_vertices.float(), torch.ones(len(rest_vertices), 1)], 1)
    return (w[:, :, None] * vh[:, None, :]).reshape(len(rest_vertices), -1)


def _is_plain(q: torch.Tensor) -> bool:
    """Whether ``q`` is a plain tensor: no gradient wanted and not under ``torch.func.jacfwd``."""
    return not q.requires_grad and not torch._C._functorch.is_functorch_wrapped_tensor(q)


def sparse_design(skin_weights: torch.Tensor, rest_vertices: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`skinning_design_matrix` (V, 4J) dense and as a sparse CSR tensor (what
    :meth:`SkinningJacobian.posed` takes for other vertices than its subset)."""
    dense = skinning_design_matrix(skin_weights, rest_vertices)
    with warnings.catch_warnings():   # "sparse CSR support is in beta": only its product with a dense matrix is used
        warnings.simplefilter("ignore", UserWarning)
        return dense, dense.to_sparse_csr()


class SkinningJacobian:
    """Posed vertices of a subset of a body's mesh and their Jacobian with respect to the pose.

    The Jacobian follows the product rule through the kinematic tree: turning joint ``j`` by
    ``dθ_ja`` turns its whole subtree about the joint by the global generator
    ``W_ja = R_p(j) (∂R_j/∂θ_ja R_jᵀ) R_p(j)ᵀ``, so a skinned vertex moves by
    ``W_ja (Σ_{k ∈ subtree(j)} w_k A_k v̂ − m_j t_j)`` with ``m_j`` its weight in the subtree.
    ``W_ja`` is the cross product with the global axis ``R_p(j) J_l(θ_j) e_a``
    (:func:`so3_left_jacobian`; :func:`rotation_derivatives` is its autograd reference).  Equal to
    ``torch.func.jacfwd`` of the skinning to float precision (tested), at a fraction of its cost.

    Args:
        body: a :class:`~hcap.body.model.SkinnedBody`.
        vertex_index: (K,) the vertices of the subset.
    """

    def __init__(self, body, vertex_index: torch.Tensor):
        self.body = body
        J = body.num_joints
        par = body.parents.tolist()
        self.parents = par
        self._parents_t = torch.tensor(par[1:])      # the parents of joints 1.. (the root has none)
        self._last = None
        subtree = torch.zeros(J, J)
        for k in range(J):
            j = k
            while j >= 0:
                subtree[j, k] = 1.0
                j = par[j]
        w = body.skin_weights[vertex_index].float()
        self.weights = w
        # subtree[j, k] = 1 when joint k is in joint j's subtree (j itself included).
        self.subtree = subtree
        self.rest_h = torch.cat([body.rest_vertices[vertex_index].float(), torch.ones(len(vertex_index), 1)], 1)
        self.phi, self.phi_csr = sparse_design(w, body.rest_vertices[vertex_index])
        # The skeleton for _plain_transforms (float64 numpy): rest joints, offsets from the parents,
        # and the pointer-doubling plan of forward_kinematics_by_doubling.
        rest = body.rest_joints.double().numpy()
        self._rest_np = rest
        self._offsets_np = rest - np.where(np.array(par)[:, None] >= 0, rest[np.maximum(par, 0)], 0.0)
        self._plan_np = [a.numpy() for a in _doubling_plan(tuple(par))]

    def transforms(self, q: torch.Tensor):
        """(axis-angles (J, 3), rotations (J, 3, 3), global transforms (J, 4, 4), skinning transforms
        (J, 3, 4)) at pose ``q`` (D,).  The last pose's are kept: a Gauss–Newton iteration needs them
        for its correspondences and its normal equations at the same pose (plain tensors only)."""
        plain = _is_plain(q)
        key = q.numpy().tobytes() if plain else None
        if key is not None and self._last is not None and self._last[0] == key:
            return self._last[1]
        out = self._plain_transforms(q.numpy()) if plain else self._transforms(q)
        if key is not None:
            self._last = (key, out)
        return out

    def _transforms(self, q: torch.Tensor):
        aa, R, G, A = pose_transforms(self.body, q[None])
        return aa[0], R[0], G[0], A[0]

    def _plain_transforms(self, q: np.ndarray):
        """:meth:`_transforms` of one pose (D,) with no gradient, in float64 numpy (returned as
        float32 tensors): on 31 joints each torch op's dispatch costs more than its arithmetic, and
        numpy's per-call cost is about a fifth of it (tested equal to :func:`pose_transforms`).
        Rodrigues' formula as :func:`hcap.so3.axis_angle_to_matrix`, the tree as
        :func:`forward_kinematics_by_doubling`."""
        J = len(self.parents)
        q = np.asarray(q, np.float64)
        aa = q[3:].reshape(J, 3)
        t2 = (aa * aa).sum(-1)
        small = t2 < 1e-8
        t2s = np.where(small, 1.0, t2)
        t = np.sqrt(t2s)
        a = np.where(small, 1.0 - t2 / 6.0, np.sin(t) / t)
        b = np.where(small, 0.5 - t2 / 24.0, (1.0 - np.cos(t)) / t2s)
        K = np.zeros((J, 3, 3))
        K[:, 2, 1], K[:, 0, 2], K[:, 1, 0] = aa[:, 0], aa[:, 1], aa[:, 2]
        K[:, 1, 2], K[:, 2, 0], K[:, 0, 1] = -aa[:, 0], -aa[:, 1], -aa[:, 2]
        R = np.eye(3) + a[:, None, None] * K + b[:, None, None] * (K @ K)
        # Slot J is the identity, the "ancestor" of the root (as in forward_kinematics_by_doubling).
        P = np.zeros((J + 1, 4, 4))
        P[:J, :3, :3] = R
        P[:J, :3, 3] = self._offsets_np
        P[0, :3, 3] += q[:3]
        P[:, 3, 3] = 1.0
        P[J, :3, :3] = np.eye(3)
        for anc in self._plan_np:
            P = P[anc] @ P
        G = P[:J]
        A = G[:, :3, :].copy()
        A[:, :, 3] -= np.einsum("jab,jb->ja", G[:, :3, :3], self._rest_np)
        return tuple(torch.from_numpy(x.astype(np.float32)) for x in (aa, R, G, A))

    def posed(self, q: torch.Tensor, design: tuple | None = None) -> torch.Tensor:
        """Posed positions (K, 3) at pose ``q`` (D,), differentiable; with ``design`` (from
        :func:`sparse_design`), of those vertices instead of the subset.

        A plain pose multiplies the sparse (CSR) design matrix, each vertex's few bones only (a
        dense Φ is ~90 % zeros; ~1.5-3x faster, the same positions: tested, and bit-equal on the
        benchmark's render here); autograd and ``jacfwd`` take the dense one."""
        dense, csr = (self.phi, self.phi_csr) if design is None else design
        A_flat = self.transforms(q)[3].transpose(-1, -2).reshape(-1, 3)
        return (csr if _is_plain(q) else dense) @ A_flat

    def __call__(self, q: torch.Tensor, joints: torch.Tensor | None = None,
                 rows: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Posed positions (K, 3) and their Jacobian (K, 3, D) at pose ``q`` (D,).

        ``joints`` (J',): differentiate by the root translation and these joints' angles only, giving
        (K, 3, 3 + 3 J') in the order of q (the tracker's held joints are never needed).
        ``rows`` (K',): only these vertices of the subset (K' rows out).
        """
        with torch.no_grad():
            aa, R, G, A = self.transforms(q.detach())
            rest_h, weights = ((self.rest_h, self.weights) if rows is None else
                               (self.rest_h.index_select(0, rows), self.weights.index_select(0, rows)))
            K = rest_h.shape[0]
            J = R.shape[0]
            X = (rest_h @ A.reshape(J * 3, 4).T).reshape(K, J, 3)   # each bone's image of each vertex
            wX = weights[..., None] * X                                   # (K, J, 3)
            v = wX.sum(1)
            Rg, tg = G[:, :3, :3], G[:, :3, 3]
            Rp = torch.cat([torch.eye(3)[None], Rg.index_select(0, self._parents_t)], 0)
            sub = self.subtree
            if joints is not None:
                aa, Rp, tg, sub = (x.index_select(0, joints) for x in (aa, Rp, tg, sub))
            Jn = aa.shape[0]
            # Global rotation axes (J', 3 xyz, 3 a) of each joint's three angles: Rp J_l.
            axes = Rp @ so3_left_jacobian(aa)
            # rel[j, k] = Σ_{l ∈ subtree(j)} w_kl X_kl − m_kj t_j: the part of vertex k that joint j
            # turns, relative to the joint (one (J', J) x (J, 3K) product).
            wX = wX.permute(1, 0, 2).reshape(J, K * 3)
            mass = sub @ weights.T                                         # (J', K)
            rel = (sub @ wX).reshape(Jn, K, 3) - mass[..., None] * tg[:, None]
            # d v_k / d θ_ja = axis_ja × rel_jk = [axis_ja]x rel_jk: per joint, the three axes' cross
            # products as one (3 c) x (3 i · 3 a) matrix, all vertices in one batched product (half
            # the time of the cross product written out over (K, J', 3) and stacked).
            ax, ay, az = axes[:, 0], axes[:, 1], axes[:, 2]                # (J', 3 a)
            zero = torch.zeros_like(ax)
            skew = torch.stack([zero, -az, ay, az, zero, -ax, -ay, ax, zero], 1).reshape(Jn, 3, 3, 3)   # (J', i, c, a)
            d_rot = torch.bmm(rel, skew.permute(0, 2, 1, 3).reshape(Jn, 3, 9))                       # (J', K, i·a)
            d = torch.empty(K, 3, 3 + 3 * Jn)
            d[:, :, :3] = torch.eye(3)
            d[:, :, 3:].view(K, 3, Jn, 3).copy_(d_rot.view(Jn, K, 3, 3).permute(1, 2, 0, 3))
        return v, d
