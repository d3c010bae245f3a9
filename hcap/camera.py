"""Cameras and the hybrid rig: the core geometric types, saved as versioned JSON.

Conventions (used everywhere in hcap):

* Pixel coordinates are 0-based, x to the right, y down; the centre of the top-left pixel is (0, 0).
* Camera space is OpenCV's: x right, y down, z forward, in metres.
* ``Rig.depth_from_color`` is the 4x4 rigid transform M that maps a point in colour-camera space to
  depth-camera space, ``X_depth = M @ X_color`` (the method's M = M_depth · M_color⁻¹).
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from hcap.errors import InputError
from hcap.io.atomic import write_text_atomic

CAMERA_FORMAT = "hcap.camera"
RIG_FORMAT = "hcap.rig"
FORMAT_VERSION = 1


@dataclass
class Camera:
    """A pinhole camera with OpenCV distortion.

    Args:
        K: (3, 3) intrinsic matrix.
        dist: OpenCV distortion coefficients (k1, k2, p1, p2[, k3, ...]); empty for none.
        size: image size as (width, height) in pixels.
        rms_px: reprojection RMS of the calibration that produced it, if any.

    Example:
        >>> cam = Camera.from_focal(525.0, (640, 480))
        >>> cam.project(np.array([[0.0, 0.0, 2.0]])).round(2).tolist()
        [[319.5, 239.5]]
    """

    K: np.ndarray
    dist: np.ndarray = field(default_factory=lambda: np.zeros(0))
    size: tuple[int, int] = (640, 480)
    rms_px: float | None = None

    def __post_init__(self) -> None:
        self.K = np.asarray(self.K, dtype=np.float64).reshape(3, 3)
        self.dist = np.asarray(self.dist, dtype=np.float64).reshape(-1)
        self.size = (int(self.size[0]), int(self.size[1]))
        if self.size[0] <= 0 or self.size[1] <= 0:
            raise ValueError(f"image size must be positive, got {self.size}")
        if not np.all(np.isfinite(self.K)) or self.K[0, 0] <= 0 or self.K[1, 1] <= 0:
            raise ValueError(f"K must be finite with positive focal lengths, got {self.K.tolist()}")

    # -- construction -------------------------------------------------------------------------
    @classmethod
    def from_focal(cls, focal: float, size: tuple[int, int], fy: float | None = None) -> "Camera":
        """A distortion-free camera with its principal point at the image centre."""
        w, h = size
        K = np.array([[focal, 0.0, (w - 1) / 2.0], [0.0, fy or focal, (h - 1) / 2.0], [0.0, 0.0, 1.0]])
        return cls(K=K, size=(w, h))

    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        return float(self.K[1, 1])

    @property
    def cx(self) -> float:
        return float(self.K[0, 2])

    @property
    def cy(self) -> float:
        return float(self.K[1, 2])

    @property
    def fov_deg(self) -> tuple[float, float]:
        """Horizontal and vertical field of view in degrees."""
        w, h = self.size
        return (math.degrees(2 * math.atan(w / (2 * self.fx))), math.degrees(2 * math.atan(h / (2 * self.fy))))

    # -- geometry -----------------------------------------------------------------------------
    def project(self, points: np.ndarray) -> np.ndarray:
        """Project camera-space points (N, 3) to pixels (N, 2), ignoring distortion."""
        p = np.asarray(points, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != 3:
            raise ValueError(f"points must be (N, 3), got {p.shape}")
        uv = p[:, :2] / p[:, 2:3]
        return uv @ self.K[:2, :2].T + self.K[:2, 2]

    def backproject(self, pixels: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """Lift pixels (N, 2) at depths (N,) in metres to camera-space points (N, 3)."""
        px = np.asarray(pixels, dtype=np.float64)
        z = np.asarray(depth, dtype=np.float64).reshape(-1)
        x = (px[:, 0] - self.cx) / self.fx * z
        y = (px[:, 1] - self.cy) / self.fy * z
        return np.stack([x, y, z], axis=1)

    def undistort_pixels(self, pixels: np.ndarray) -> np.ndarray:
        """Remove lens distortion from pixel coordinates (N, 2); the result is in the same K."""
        px = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
        if self.dist.size == 0 or not np.any(self.dist):
            return px.copy()

        out = cv2.undistortPoints(px.reshape(-1, 1, 2), self.K, self.dist, P=self.K)
        return out.reshape(-1, 2)

    def scaled(self, size: tuple[int, int]) -> "Camera":
        """The same camera for an image resized to ``size`` (width, height)."""
        sx, sy = size[0] / self.size[0], size[1] / self.size[1]
        K = self.K.copy()
        K[0, :] *= sx
        K[1, :] *= sy
        # Keep pixel-centre convention: centre of pixel 0 stays at 0.
        K[0, 2] = (self.cx + 0.5) * sx - 0.5
        K[1, 2] = (self.cy + 0.5) * sy - 0.5
        return Camera(K=K, dist=self.dist.copy(), size=size, rms_px=self.rms_px)

    # -- serialisation ------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {"K": self.K.tolist(), "dist": self.dist.tolist(), "size": list(self.size)}
        if self.rms_px is not None:
            d["rms_px"] = float(self.rms_px)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any], source: str | os.PathLike = "<camera>") -> "Camera":
        """Read a camera from ``{"K", "dist", "size"}`` or ``{"fx", "fy", "cx", "cy", "width", "height"}``."""
        try:
            if "K" in d:
                K = np.asarray(d["K"], dtype=np.float64)
                if K.shape != (3, 3):
                    raise InputError(source, f"'K' must be 3x3, got shape {list(K.shape)}")
                size = d.get("size") or [d.get("width"), d.get("height")]
            elif "fx" in d:
                K = np.array([[d["fx"], 0.0, d["cx"]], [0.0, d.get("fy", d["fx"]), d["cy"]], [0.0, 0.0, 1.0]])
                size = d.get("size") or [d.get("width"), d.get("height")]
            else:
                raise InputError(source, "camera needs 'K' (3x3) or 'fx', 'fy', 'cx', 'cy'")
            if size is None or len(size) != 2 or any(s is None for s in size):
                raise InputError(source, "camera needs its image 'size' [width, height] (or 'width' and 'height')")
            return cls(K=K, dist=np.asarray(d.get("dist", []), dtype=np.float64), size=tuple(size), rms_px=d.get("rms_px"))
        except InputError:
            raise
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(source, f"invalid camera: {exc}") from None

    def save(self, path: str | os.PathLike) -> None:
        write_json(path, {"format": CAMERA_FORMAT, "version": FORMAT_VERSION, **self.to_dict()})

    @classmethod
    def load(cls, path: str | os.PathLike) -> "Camera":
        """Load a camera JSON (hcap's own, a bare intrinsics dict, or the depth camera of a rig)."""
        d = read_json(path)
        if d.get("format") == RIG_FORMAT:
            return Rig.from_dict(d, path).depth
        return cls.from_dict(d, path)


@dataclass
class Rig:
    """The hybrid camera rig: a long-focus colour camera and a depth camera.

    Args:
        color: the face (colour) camera.
        depth: the depth camera (intrinsics of its depth image).
        depth_from_color: (4, 4) transform, metres, mapping colour-camera points to depth-camera points.
        stereo_rms_px: reprojection RMS of the stereo calibration, if calibrated.
        extra: anything else a calibration reports (per-view errors, board, ...), kept verbatim.
    """

    color: Camera
    depth: Camera
    depth_from_color: np.ndarray = field(default_factory=lambda: np.eye(4))
    stereo_rms_px: float | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        M = np.asarray(self.depth_from_color, dtype=np.float64)
        if M.shape != (4, 4):
            raise ValueError(f"depth_from_color must be 4x4, got {M.shape}")
        R = M[:3, :3]
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0:
            raise ValueError("depth_from_color must be a rigid transform (its 3x3 block a rotation)")
        self.depth_from_color = M

    @property
    def color_from_depth(self) -> np.ndarray:
        """Inverse of :attr:`depth_from_color` (maps depth-camera points to colour-camera points)."""
        return invert_rigid(self.depth_from_color)

    @property
    def baseline_m(self) -> float:
        return float(np.linalg.norm(self.depth_from_color[:3, 3]))

    def to_dict(self) -> dict[str, Any]:
        d = {
            "format": RIG_FORMAT,
            "version": FORMAT_VERSION,
            "color": self.color.to_dict(),
            "depth": self.depth.to_dict(),
            "depth_from_color": self.depth_from_color.tolist(),
        }
        if self.stereo_rms_px is not None:
            d["stereo_rms_px"] = float(self.stereo_rms_px)
        d.update({k: v for k, v in self.extra.items() if k not in d})
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any], source: str | os.PathLike = "<rig>") -> "Rig":
        if d.get("format") not in (None, RIG_FORMAT):
            raise InputError(source, f"not a rig file (format {d.get('format')!r})")
        if int(d.get("version", FORMAT_VERSION)) > FORMAT_VERSION:
            raise InputError(source, f"rig format version {d['version']} is newer than this hcap reads ({FORMAT_VERSION})")
        for key in ("color", "depth", "depth_from_color"):
            if key not in d:
                raise InputError(source, f"missing key '{key}'")
        try:
            known = {"format", "version", "color", "depth", "depth_from_color", "stereo_rms_px"}
            return cls(
                color=Camera.from_dict(d["color"], source),
                depth=Camera.from_dict(d["depth"], source),
                depth_from_color=np.asarray(d["depth_from_color"], dtype=np.float64),
                stereo_rms_px=d.get("stereo_rms_px"),
                extra={k: v for k, v in d.items() if k not in known},
            )
        except ValueError as exc:
            raise InputError(source, str(exc)) from None

    def save(self, path: str | os.PathLike) -> None:
        write_json(path, self.to_dict())

    @classmethod
    def load(cls, path: str | os.PathLike) -> "Rig":
        return cls.from_dict(read_json(path), path)


def invert_rigid(M: np.ndarray) -> np.ndarray:
    """Inverse of a 4x4 rigid transform.

    Example:
        >>> M = np.eye(4); M[:3, 3] = [0.1, 0.0, 0.0]
        >>> (invert_rigid(M) @ M).round(6).tolist() == np.eye(4).tolist()
        True
    """
    M = np.asarray(M, dtype=np.float64)
    out = np.eye(4)
    out[:3, :3] = M[:3, :3].T
    out[:3, 3] = -M[:3, :3].T @ M[:3, 3]
    return out


def read_json(path: str | os.PathLike) -> dict[str, Any]:
    """Read a JSON object, with errors that name the file."""
    p = Path(path)
    if not p.is_file():
        raise InputError(p, "file not found")
    try:
        d = json.loads(p.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(p, f"not valid JSON ({exc})") from None
    if not isinstance(d, dict):
        raise InputError(p, "expected a JSON object")
    return d


def write_json(path: str | os.PathLike, obj: Any) -> None:
    """Write JSON atomically (a reader never sees a half-written file)."""
    write_text_atomic(path, json.dumps(obj, indent=2, default=_json_default) + "\n")


def _json_default(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")
