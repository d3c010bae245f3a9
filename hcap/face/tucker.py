"""Truncated Tucker decomposition by higher-order SVD (HOSVD), the one routine every face-model builder uses.

A 3-way data tensor ``X`` (vertex coordinates x identities x expressions) is written as

    X ≈ G ×₁ U₁ ×₂ U₂ ×₃ U₃

with orthonormal factor matrices ``U_n`` (the leading left singular vectors of the mode-n unfolding)
and the core ``G = X ×₁ U₁ᵀ ×₂ U₂ᵀ ×₃ U₃ᵀ``.  A mode whose rank is ``None`` is kept whole (its factor
is the identity and is not stored), which is how the bilinear face model keeps every vertex
(Vlasic et al. 2005; Cao et al., FaceWarehouse 2014: 34530·3 x 150 x 47 truncated to 50 x 25).

Example:
    >>> import torch
    >>> g = torch.Generator().manual_seed(0)
    >>> X = torch.einsum("ia,jb,kc,abc->ijk", torch.randn(6, 2, generator=g), torch.randn(5, 2, generator=g),
    ...                  torch.randn(4, 3, generator=g), torch.randn(2, 2, 3, generator=g))
    >>> t = hosvd(X, (None, 2, 3))
    >>> t.core.shape, [None if u is None else tuple(u.shape) for u in t.factors]
    (torch.Size([6, 2, 3]), [None, (5, 2), (4, 3)])
    >>> bool(torch.allclose(t.reconstruct(), X, atol=1e-5))
    True
"""

from __future__ import annotations

from typing import NamedTuple, Sequence

import torch
from torch import Tensor


class Tucker(NamedTuple):
    """A Tucker decomposition: ``core`` (r₁, r₂, r₃) and one factor (n_k, r_k) per mode (``None`` = kept whole)."""

    core: Tensor
    factors: tuple[Tensor | None, ...]
    singular_values: tuple[Tensor | None, ...]

    def reconstruct(self) -> Tensor:
        out = self.core
        for mode, u in enumerate(self.factors):
            if u is not None:
                out = mode_product(out, u, mode)
        return out


def unfold(tensor: Tensor, mode: int) -> Tensor:
    """Mode-``mode`` unfolding: (n_mode, product of the other sizes)."""
    return tensor.movedim(mode, 0).reshape(tensor.shape[mode], -1)


def mode_product(tensor: Tensor, matrix: Tensor, mode: int) -> Tensor:
    """``tensor ×_mode matrix``: contracts axis ``mode`` (size r) with ``matrix`` (n, r), giving size n there."""
    moved = tensor.movedim(mode, -1)
    return (moved @ matrix.T).movedim(-1, mode)


def leading_singular_vectors(matrix: Tensor, rank: int) -> tuple[Tensor, Tensor]:
    """The ``rank`` leading left singular vectors (n, rank) and singular values of ``matrix`` (n, m).

    Computed from the n x n Gram matrix (n is the small side here: identities or expressions, while m
    is vertices x the other mode), in float64 for accuracy.  Signs are fixed so that each vector's
    largest-magnitude entry is positive: the same data always gives the same factors.
    """
    n = matrix.shape[0]
    if not 1 <= rank <= n:
        raise ValueError(f"rank must be in [1, {n}], got {rank}")
    m = matrix.to(torch.float64)
    gram = m @ m.T
    evals, evecs = torch.linalg.eigh(gram)
    order = torch.argsort(evals, descending=True)[:rank]
    u = evecs[:, order]
    s = evals[order].clamp_min(0).sqrt()
    idx = u.abs().argmax(dim=0)
    signs = torch.sign(u[idx, torch.arange(rank)])
    signs[signs == 0] = 1
    return u * signs, s


def hosvd(tensor: Tensor, ranks: Sequence[int | None]) -> Tucker:
    """Truncated HOSVD of a 3-way ``tensor`` (n₁, n₂, n₃) to ``ranks`` (each an int or ``None`` to keep the mode whole).

    Returns the core and factors in the input's dtype.  Truncation keeps the directions of largest
    variance of each mode separately (not the optimal Tucker fit, which needs HOOI; HOSVD is what the
    multilinear face models use and is within a factor sqrt(3) of optimal).
    """
    if tensor.ndim != 3:
        raise ValueError(f"tensor must be 3-way, got shape {tuple(tensor.shape)}")
    if len(ranks) != 3:
        raise ValueError(f"need one rank per mode, got {ranks}")
    factors: list[Tensor | None] = []
    svals: list[Tensor | None] = []
    core = tensor.to(torch.float64)
    for mode, rank in enumerate(ranks):
        if rank is None:
            factors.append(None)
            svals.append(None)
            continue
        u, s = leading_singular_vectors(unfold(tensor, mode), int(rank))
        factors.append(u)
        svals.append(s)
    for mode, u in enumerate(factors):
        if u is not None:
            core = mode_product(core, u.T, mode)
    dt = tensor.dtype
    return Tucker(core.to(dt), tuple(None if u is None else u.to(dt) for u in factors),
                  tuple(None if s is None else s.to(dt) for s in svals))
