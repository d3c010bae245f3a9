"""The skinned body model: a mesh with an embedded skeleton, posed by linear blend skinning.

Model frame: Y up, metres, the person facing +Z, feet near ``y = 0`` in the rest pose (the shipped
default stands with its soles at ``y = 0``).  Camera space is reached through the root: the tracker's
root rotation and translation carry the model frame into the depth camera's (OpenCV) frame.

Pose vector ``q`` (B, 3 + 3J): root translation (metres, the offset of the root joint from its rest
position), then one axis-angle vector per joint in the rest-aligned frames of :mod:`hcap.body.lbs`
(joint 0 = root rotation, about the root joint).  ``q = 0`` is the rest pose.

A body file is an ``.npz`` (read with ``allow_pickle=False``) holding:

=================  =========  ==========================================================
key                shape      meaning
=================  =========  ==========================================================
rest_vertices      (V, 3)     float32, metres, model frame
faces              (F, 3)     int32 triangles, counter-clockwise seen from outside
parents            (J,)       int32, -1 for the root, parents before children
joint_names        (J,)       unicode
rest_joints        (J, 3)     float32, metres
skin_weights       (V, J)     float32, rows sum to 1
limits_lo/hi       (J, 3)     float32 radians, box limits of each joint's axis-angle
=================  =========  ==========================================================
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from hcap.body.lbs import axis_angle_to_matrix, forward_kinematics, linear_blend_skinning, split_pose
from hcap.errors import InputError
from hcap.io.arrays import read_npz
from hcap.io.atomic import save_npz_atomic

BODY_FORMAT = "hcap.body"
BODY_VERSION = 1
REQUIRED_KEYS = ("rest_vertices", "faces", "parents", "joint_names", "rest_joints", "skin_weights", "limits_lo", "limits_hi")


def default_body_path() -> Path:
    """Path of the shipped default body (built by ``scripts/build_body_default.py``)."""
    return Path(__file__).resolve().parent.parent / "assets" / "body_default.npz"


@dataclass
class BodyOutput:
    """What :meth:`SkinnedBody.forward` returns."""

    vertices: torch.Tensor  # (B, V, 3) posed vertices, metres
    joints: torch.Tensor  # (B, J, 3) posed joint positions, metres
    transforms: torch.Tensor  # (B, J, 4, 4) global joint transforms (rest-aligned local -> model frame)


def validate_body_arrays(arrays: dict[str, np.ndarray], source: str | os.PathLike = "<body>") -> dict[str, np.ndarray]:
    """Check a body's arrays (shapes, indices, weights) and return them with canonical dtypes.

    Raises:
        InputError: naming ``source`` and the first problem found.
    """
    missing = [k for k in REQUIRED_KEYS if k not in arrays]
    if missing:
        raise InputError(source, f"not a body file: missing {', '.join(missing)}")
    out = {}
    v = np.asarray(arrays["rest_vertices"], dtype=np.float32)
    f = np.asarray(arrays["faces"])
    par = np.asarray(arrays["parents"])
    names = np.asarray(arrays["joint_names"])
    joints = np.asarray(arrays["rest_joints"], dtype=np.float32)
    w = np.asarray(arrays["skin_weights"], dtype=np.float32)
    lo = np.asarray(arrays["limits_lo"], dtype=np.float32)
    hi = np.asarray(arrays["limits_hi"], dtype=np.float32)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
        raise InputError(source, f"rest_vertices must be (V, 3) with V > 0, got {list(v.shape)}")
    if not np.all(np.isfinite(v)):
        raise InputError(source, "rest_vertices contain NaN or infinity")
    if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
        raise InputError(source, f"faces must be (F, 3) triangles with F > 0, got {list(f.shape)}")
    if not np.issubdtype(f.dtype, np.integer) or f.min() < 0 or f.max() >= len(v):
        raise InputError(source, f"faces must be integer vertex indices in [0, {len(v)})")
    J = len(par)
    if par.ndim != 1 or J == 0 or par[0] != -1 or np.any(par[1:] < 0) or np.any(par[1:] >= np.arange(1, J)):
        raise InputError(source, "parents must be (J,) with -1 at the root (index 0) and each parent before its child")
    if names.shape != (J,) or len(set(names.tolist())) != J:
        raise InputError(source, f"joint_names must be {J} distinct names, got shape {list(names.shape)}")
    if joints.shape != (J, 3) or not np.all(np.isfinite(joints)):
        raise InputError(source, f"rest_joints must be finite ({J}, 3), got {list(joints.shape)}")
    if w.shape != (len(v), J):
        raise InputError(source, f"skin_weights must be ({len(v)}, {J}), got {list(w.shape)}")
    if not np.all(np.isfinite(w)) or w.min() < 0 or np.abs(w.sum(1) - 1).max() > 1e-3:
        raise InputError(source, "skin_weights must be non-negative with each vertex's weights summing to 1")
    for name, lim in (("limits_lo", lo), ("limits_hi", hi)):
        if lim.shape != (J, 3) or np.any(np.isnan(lim)):
            raise InputError(source, f"{name} must be ({J}, 3), got {list(lim.shape)}")
    if np.any(lo > hi):
        raise InputError(source, "limits_lo must not exceed limits_hi")
    out.update(rest_vertices=v, faces=f.astype(np.int64), parents=par.astype(np.int64), joint_names=names.astype(str),
               rest_joints=joints, skin_weights=w, limits_lo=lo, limits_hi=hi)
    return out


class SkinnedBody(nn.Module):
    """A skinned body: mesh, joint hierarchy, rest joints and skin weights as buffers.

    Args:
        rest_vertices: (V, 3) metres. faces: (F, 3). parents: (J,). joint_names: J names.
        rest_joints: (J, 3) metres. skin_weights: (V, J). limits_lo, limits_hi: (J, 3) radians.

    Example:
        >>> body = SkinnedBody.load("default")
        >>> out = body(body.zero_pose(2))
        >>> out.vertices.shape[0], out.joints.shape[1] == body.num_joints
        (2, True)
        >>> bool(torch.allclose(out.vertices[0], body.rest_vertices, atol=1e-6))
        True
    """

    rest_vertices: torch.Tensor
    faces: torch.Tensor
    parents: torch.Tensor
    rest_joints: torch.Tensor
    skin_weights: torch.Tensor
    limits_lo: torch.Tensor
    limits_hi: torch.Tensor

    def __init__(self, rest_vertices, faces, parents, joint_names, rest_joints, skin_weights, limits_lo, limits_hi,
                 source: str | os.PathLike = "<body>"):
        super().__init__()
        a = validate_body_arrays(dict(rest_vertices=rest_vertices, faces=faces, parents=parents, joint_names=joint_names,
                                      rest_joints=rest_joints, skin_weights=skin_weights, limits_lo=limits_lo,
                                      limits_hi=limits_hi), source)
        self.joint_names: list[str] = list(a["joint_names"])
        for k in ("rest_vertices", "faces", "parents", "rest_joints", "skin_weights", "limits_lo", "limits_hi"):
            self.register_buffer(k, torch.from_numpy(np.ascontiguousarray(a[k])))

    # -- construction -------------------------------------------------------------------------
    @classmethod
    def load(cls, which: str | os.PathLike = "default") -> "SkinnedBody":
        """Load ``"default"`` (the shipped MakeHuman body) or a body ``.npz`` path."""
        path = default_body_path() if str(which) == "default" else Path(which)

        arrays = validate_body_arrays(read_npz(path, "a body file"), path)
        return cls(**{k: arrays[k] for k in REQUIRED_KEYS}, source=path)

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The body as the arrays of a body file (see the module doc)."""
        d = {k: getattr(self, k).detach().cpu().numpy() for k in
             ("rest_vertices", "faces", "parents", "rest_joints", "skin_weights", "limits_lo", "limits_hi")}
        d["faces"] = d["faces"].astype(np.int32)
        d["parents"] = d["parents"].astype(np.int32)
        d["joint_names"] = np.array(self.joint_names)
        d["format"] = np.array(BODY_FORMAT)
        d["version"] = np.array(BODY_VERSION)
        return d

    def save(self, path: str | os.PathLike) -> None:
        """Write the body file atomically."""
        save_npz_atomic(path, **self.to_arrays())

    # -- sizes and helpers --------------------------------------------------------------------
    @property
    def num_joints(self) -> int:
        return int(self.parents.shape[0])

    @property
    def num_vertices(self) -> int:
        return int(self.rest_vertices.shape[0])

    @property
    def pose_dim(self) -> int:
        """Length of a pose vector: 3 + 3J."""
        return 3 + 3 * self.num_joints

    def joint_index(self, name: str) -> int:
        try:
            return self.joint_names.index(name)
        except ValueError:
            raise InputError(name, f"unknown joint (the body has {', '.join(self.joint_names)})") from None

    def vertex_areas(self) -> torch.Tensor:
        """(V,) rest-pose area around each vertex (a third of its triangles' areas), m².

        The default body's decimation keeps detail where the surface curves, so vertices are dense on
        the hands, feet and face and sparse on the legs and torso (hands: 16 % of the vertices for 4 %
        of the area); energies summing over vertices can weight them by these areas.

        Example:
            >>> body = SkinnedBody.load("default")
            >>> 1.4 < float(body.vertex_areas().sum()) < 2.2   # a person's skin, m²
            True
        """
        v = self.rest_vertices.double()
        f = self.faces
        a = 0.5 * torch.linalg.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]).norm(dim=1)
        out = torch.zeros(self.num_vertices, dtype=torch.float64).index_add_(0, f.reshape(-1), (a / 3).repeat_interleave(3))
        return out.to(self.rest_vertices.dtype)

    def zero_pose(self, batch: int = 1) -> torch.Tensor:
        """Rest-pose vectors (B, 3 + 3J) of zeros."""
        return torch.zeros(batch, self.pose_dim, dtype=self.rest_vertices.dtype, device=self.rest_vertices.device)

    def pose_limits(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Lower and upper bounds (3 + 3J,) of ``q``; the translation is unbounded (±inf)."""
        inf = torch.full((3,), float("inf"), dtype=self.limits_lo.dtype, device=self.limits_lo.device)
        return torch.cat([-inf, self.limits_lo.reshape(-1)]), torch.cat([inf, self.limits_hi.reshape(-1)])

    # -- posing -------------------------------------------------------------------------------
    def forward(self, q: torch.Tensor) -> BodyOutput:
        """Pose the body: ``q`` (B, 3 + 3J) -> :class:`BodyOutput` (vertices, joints, transforms)."""
        if q.ndim != 2 or q.shape[1] != self.pose_dim:
            raise ValueError(f"q must have shape (B, {self.pose_dim}), got {tuple(q.shape)}")
        t, aa = split_pose(q, self.num_joints)
        G = forward_kinematics(axis_angle_to_matrix(aa), self.rest_joints, self.parents, t)
        verts = linear_blend_skinning(self.rest_vertices, self.skin_weights, G, self.rest_joints)
        return BodyOutput(vertices=verts, joints=G[..., :3, 3], transforms=G)

    def joints(self, q: torch.Tensor) -> torch.Tensor:
        """The joint positions (B, J, 3) of poses ``q`` (B, 3 + 3J): :meth:`forward`'s ``joints``
        without skinning the vertices (a take's poses at once cost no memory for meshes)."""
        if q.ndim != 2 or q.shape[1] != self.pose_dim:
            raise ValueError(f"q must have shape (B, {self.pose_dim}), got {tuple(q.shape)}")
        t, aa = split_pose(q, self.num_joints)
        return forward_kinematics(axis_angle_to_matrix(aa), self.rest_joints, self.parents, t)[..., :3, 3]
