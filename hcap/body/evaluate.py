"""Accuracy of tracked joints against ground truth: mean per-joint position error (MPJPE).

Example:
    >>> gt = np.zeros((2, 3, 3)); pred = gt.copy(); pred[:, 0, 0] = 0.03      # joint 0 off by 3 cm
    >>> r = mpjpe(pred, gt, ["a", "b", "c"])
    >>> round(r.mean_mm, 3), r.per_joint_mm.tolist()
    (10.0, [30.0, 0.0, 0.0])
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hcap.errors import InputError
from hcap.io.arrays import read_npy


@dataclass
class MpjpeResult:
    """MPJPE over all frames and joints, and broken down per joint and per frame (millimetres)."""

    mean_mm: float
    median_mm: float
    per_joint_mm: np.ndarray   # (J,)
    per_frame_mm: np.ndarray   # (F,)
    joint_names: list[str]

    def to_dict(self) -> dict:
        return {
            "mpjpe_mm": self.mean_mm,
            "median_mm": self.median_mm,
            "frames": int(len(self.per_frame_mm)),
            "joints": int(len(self.per_joint_mm)),
            "per_joint_mm": {n: float(e) for n, e in zip(self.joint_names, self.per_joint_mm)},
            "per_frame_mm": [float(e) for e in self.per_frame_mm],
        }


def mpjpe(pred: np.ndarray, gt: np.ndarray, joint_names: list[str] | None = None) -> MpjpeResult:
    """MPJPE of predicted joints (F, J, 3) against ground truth (F, J, 3), both in metres.

    Raises:
        ValueError: shapes differ or values are not finite.
    """
    p = np.asarray(pred, dtype=np.float64)
    g = np.asarray(gt, dtype=np.float64)
    if p.ndim != 3 or p.shape[-1] != 3:
        raise ValueError(f"predicted joints must be (F, J, 3), got {list(p.shape)}")
    if g.shape != p.shape:
        raise ValueError(f"predicted joints {list(p.shape)} and ground truth {list(g.shape)} differ in shape")
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(g))):
        raise ValueError("joints contain NaN or infinity")
    err = np.linalg.norm(p - g, axis=-1) * 1000.0   # (F, J) mm
    names = list(joint_names) if joint_names is not None else [str(j) for j in range(p.shape[1])]
    return MpjpeResult(float(err.mean()), float(np.median(err)), err.mean(0), err.mean(1), names)


def load_joints(path: str | os.PathLike) -> np.ndarray:
    """Read a joints ``.npy`` (F, J, 3) float array, with errors naming the file."""
    p = Path(path)
    a = read_npy(p, "joints (F, J, 3)")
    if a.ndim != 3 or a.shape[-1] != 3 or not np.issubdtype(a.dtype, np.floating):
        raise InputError(p, f"expected float joints of shape (F, J, 3), got {a.dtype} {list(a.shape)}")
    if not np.all(np.isfinite(a)):
        raise InputError(p, "joints contain NaN or infinity")
    return a


def evaluate_files(pred_path: str | os.PathLike, gt_path: str | os.PathLike,
                   joint_names: list[str] | None = None) -> MpjpeResult:
    """MPJPE of two joints files; shape mismatches are :class:`InputError` naming both."""
    pred, gt = load_joints(pred_path), load_joints(gt_path)
    if pred.shape != gt.shape:
        raise InputError(pred_path, f"has shape {list(pred.shape)} but {gt_path} has {list(gt.shape)} "
                                    "(same frames and joints needed)")
    if joint_names is not None and len(joint_names) != pred.shape[1]:
        joint_names = None
    return mpjpe(pred, gt, joint_names)
