"""Bright-pixel counting: the per-frame signal that flash detection works on.

A pixel is *bright* when any of its channels reaches ``level``, a fixed fraction of the format's
white (0.9 of 255 for 8-bit video).  Why a near-white level rather than mean brightness: auto
exposure keeps a scene's mean near mid-grey whatever the room light does, so the mean follows the
lighting slowly and a flash only briefly; but a flash adds more light in one frame than the
exposure loop can take back, so lit pixels run up to white.  The *count* of near-white pixels is
therefore small and stable between flashes (slow auto-exposure drift moves it little, and what it
moves is removed by the running baseline in :mod:`hcap.sync.events`) and jumps during one.  Any
channel, not the grey value: a coloured flash (or a green test card, as in ``Megamind_bugy.avi``
frame 100) saturates one channel while its grey value stays mid-range.

The pass over a stream (:func:`measure_stream`) also keeps the few raw frames around each
candidate flash, because sub-frame onset estimation needs their pixels (see
:func:`hcap.sync.events.lit_fractions`).  Everything else is reduced to one number per frame.
"""

from __future__ import annotations

import collections
import logging
from dataclasses import dataclass, field

import cv2
import numpy as np

from hcap.errors import InputError

log = logging.getLogger(__name__)


@dataclass
class BrightnessConfig:
    """How bright pixels are counted and which frames are kept for sub-frame estimation."""

    # Fraction of white a channel must reach to count as bright.  0.9: well above what auto
    # exposure leaves in a normally exposed scene, reached by any flash that is seen at all.
    level_fraction: float = 0.9
    # White of the frames; 0 takes the dtype's maximum (255 for 8-bit video).  Set it for
    # sensors that fill only part of their container, e.g. 1023 for a 10-bit IR stream in uint16.
    white: float = 0.0
    # Seconds of past frames that give the online baseline deciding which frames to keep.
    online_baseline_s: float = 1.0
    # Frames kept before and after a candidate: the reference (unlit) frames and the partially
    # lit ones either side of the flash.
    keep_before: int = 6
    keep_after: int = 6
    # Upper bound on kept frames (memory): a scene that is "candidate" all the time is no flash
    # sequence; beyond this, events fall back to the count-based onset estimate.
    max_kept_frames: int = 3000

    def __post_init__(self):
        if not 0.0 < self.level_fraction <= 1.0:
            raise ValueError(f"level_fraction must be in (0, 1], got {self.level_fraction}")
        if self.white < 0:
            raise ValueError(f"white must be >= 0 (0: from the dtype), got {self.white}")
        if self.keep_before < 3 or self.keep_after < 2:
            raise ValueError("keep_before must be >= 3 and keep_after >= 2 (reference and partial frames)")


def white_level(dtype: np.dtype) -> float:
    """The value of white for an image dtype: the integer maximum, or 1.0 for floats.

    >>> white_level(np.dtype(np.uint8)), white_level(np.dtype(np.uint16)), white_level(np.dtype(np.float32))
    (255.0, 65535.0, 1.0)
    """
    dtype = np.dtype(dtype)
    if np.issubdtype(dtype, np.integer):
        return float(np.iinfo(dtype).max)
    return 1.0


def count_bright(image: np.ndarray, level: float) -> int:
    """Number of pixels of ``image`` (H, W) or (H, W, C) with any channel >= ``level``.

    Uses OpenCV's ``compare``/``inRange`` kernels: one pass over the frame, no temporaries of
    frame size in float (about 0.1 ms for a 640x480 BGR frame).

    >>> img = np.zeros((4, 5, 3), np.uint8)
    >>> img[0, 0] = (0, 250, 0); img[1, 1] = 255; img[2, 2] = (200, 200, 200)
    >>> count_bright(img, 230)
    2
    >>> count_bright(img[..., 1], 230)
    2
    """
    if image.ndim == 2:
        return int(cv2.countNonZero(cv2.compare(image, level, cv2.CMP_GE)))
    if image.ndim != 3:
        raise ValueError(f"expected an (H, W) or (H, W, C) image, got shape {image.shape}")
    c = image.shape[2]
    if c == 1:
        return count_bright(image[..., 0], level)
    below = _below_level(level, image.dtype)
    dark = cv2.inRange(image, (0,) * c if c <= 4 else 0, (below,) * c)
    return int(image.shape[0] * image.shape[1] - cv2.countNonZero(dark))


def _below_level(level: float, dtype: np.dtype) -> float:
    # inRange is inclusive: "all channels <= below" is "no channel >= level".
    if np.issubdtype(dtype, np.integer):
        return float(np.ceil(level) - 1)
    return float(np.nextafter(np.float32(level), np.float32(-np.inf)))


def brightness_image(image: np.ndarray) -> np.ndarray:
    """Per-pixel brightness (max over channels) as float32 (H, W); the same quantity that
    :func:`count_bright` thresholds.

    >>> brightness_image(np.array([[[10, 200, 30]]], np.uint8))
    array([[200.]], dtype=float32)
    """
    if image.ndim == 2:
        return image.astype(np.float32)
    if image.ndim == 3 and image.shape[2] == 1:
        return image[..., 0].astype(np.float32)
    if image.ndim != 3:
        raise ValueError(f"expected an (H, W) or (H, W, C) image, got shape {image.shape}")
    out = image[..., 0]
    for k in range(1, image.shape[2]):
        out = np.maximum(out, image[..., k])
    return out.astype(np.float32)


@dataclass
class BrightnessTrace:
    """The bright-pixel signal of one stream.

    Attributes:
        path: the recording.
        time_s: (N,) frame times in the stream's own clock (seconds; start of exposure).
        fraction: (N,) fraction of pixels that are bright in each frame.
        n_pixels: pixels per frame.
        level: the brightness level used (in the frames' units).
        white: the white value of the frames' dtype.
        fps: frame rate (declared, given, or from the timestamps).
        frame_period_s: median frame interval in seconds.
        kept: raw frames around candidate flashes, by frame index.
    """

    path: str
    time_s: np.ndarray
    fraction: np.ndarray
    n_pixels: int
    level: float
    white: float
    fps: float
    frame_period_s: float
    kept: dict[int, np.ndarray] = field(default_factory=dict, repr=False)

    def __len__(self) -> int:
        return len(self.fraction)


def measure_stream(source, config: BrightnessConfig | None = None, keep_rise_fraction: float = 0.025,
                   progress: bool = False) -> BrightnessTrace:
    """Count bright pixels in every frame of ``source`` (a :class:`hcap.io.FrameSource`).

    Frame times come from the source (its timestamps, else index / fps); a source with neither
    is an :class:`InputError`.  A frame whose bright fraction rises ``keep_rise_fraction`` above
    the median of the past ``online_baseline_s`` is a candidate flash, and it and its neighbours
    are kept for sub-frame timing (:func:`hcap.sync.synchronize` passes half the detection
    threshold, so every frame the detector accepts later was kept).
    """
    from tqdm import tqdm

    cfg = config or BrightnessConfig()
    path = str(getattr(source, "path", "<frames>"))
    fps = source.measured_fps() if hasattr(source, "measured_fps") else getattr(source, "fps", None)
    if not fps or not np.isfinite(fps) or fps <= 0:
        raise InputError(path, "frame rate unknown: give the frame rate (--fps) or a timestamps CSV")
    window = max(3, int(round(cfg.online_baseline_s * fps)))
    recent: collections.deque[np.ndarray] = collections.deque(maxlen=cfg.keep_before)
    recent_idx: collections.deque[int] = collections.deque(maxlen=cfg.keep_before)
    history: collections.deque[float] = collections.deque(maxlen=window)
    kept: dict[int, np.ndarray] = {}
    keep_until = -1
    fractions: list[float] = []
    times: list[float] = []
    level = n_pixels = white = None
    shape = None
    total = len(source) if hasattr(source, "__len__") else None
    # disable=None: a progress bar only when stderr is a terminal (logs and CI stay clean).
    for frame in tqdm(source, total=total, desc=f"bright pixels {getattr(source, 'path', '')}", unit="frame",
                      disable=None if progress else True, leave=False):
        img = frame.image
        if shape is None:
            shape, white = img.shape, (cfg.white or white_level(img.dtype))
            level = cfg.level_fraction * white
            n_pixels = img.shape[0] * img.shape[1]
        elif img.shape != shape:
            raise InputError(path, f"frame {frame.index} is {img.shape}, earlier frames were {shape}")
        f = count_bright(img, level) / n_pixels
        t = frame.time_s if frame.time_s is not None else frame.index / fps
        if history and f - sorted(history)[len(history) // 2] > keep_rise_fraction and len(kept) < cfg.max_kept_frames:
            for j, im in zip(recent_idx, recent):
                kept.setdefault(j, im)
            keep_until = frame.index + cfg.keep_after
        if frame.index <= keep_until and len(kept) < cfg.max_kept_frames:
            kept[frame.index] = img
        recent.append(img)
        recent_idx.append(frame.index)
        history.append(f)
        fractions.append(f)
        times.append(float(t))
    if not fractions:
        raise InputError(path, "no frames")
    if len(kept) >= cfg.max_kept_frames:
        log.warning("%s: more than %d frames near candidate flashes; later events use count-based timing",
                    path, cfg.max_kept_frames)
    time_s = np.asarray(times)
    period = float(np.median(np.diff(time_s))) if len(time_s) > 1 else 1.0 / fps
    return BrightnessTrace(path, time_s, np.asarray(fractions), int(n_pixels), float(level), float(white),
                           float(fps), period, kept)
