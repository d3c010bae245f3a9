"""Lit-pixel counting: the per-frame signal that flash detection works on.

A pixel is *lit* in a frame when any of its channels reaches ``level`` (a fixed fraction of the
format's white, 0.9 of 255 for 8-bit video) **or** when its brightness rises ``rise_fraction`` of
white above the same pixel in the frames around it: above the darker of its minimum over the
``rise_window_s`` before and above its minimum over the ``rise_window_s`` after.

Why both.  Near-white: auto exposure keeps a scene's mean near mid-grey, but a flash adds more
light in one frame than the exposure loop can take back, so lit pixels run up to white; the count
of near-white pixels is small and stable between flashes and jumps during one.  The rise: a flash
that lifts a mid-grey scene by less than the way to white (a phone LED on a dim room, a short
exposure) never reaches that level, but it lifts many pixels well above their own past *and*
future, which is what a flash is (light that comes and goes).  A lasting change (a lamp switched
on, a cut to a brighter shot) is above the past but not above the future, so it does not rise;
a bright object moving across the view rises where it passes, at a steady rate that the running
baseline of :mod:`hcap.sync.events` removes.  Any channel, not the grey value: a coloured flash
(or a green test card, as in ``Megamind_bugy.avi`` frame 100) saturates one channel while its grey
value stays mid-range.

The rise needs the frames after a frame, so the pass over a stream (:func:`measure_stream`) holds
``rise_window_s`` of frames in hand.  It also keeps the few raw frames around each candidate
flash, because sub-frame onset estimation needs their pixels (see
:func:`hcap.sync.events.lit_fractions`).  Everything else is reduced to one number per frame.
"""

from __future__ import annotations

import collections
import logging
from dataclasses import dataclass, field

import cv2
import numpy as np
from tqdm import tqdm

from hcap.errors import InputError

log = logging.getLogger(__name__)


@dataclass
class BrightnessConfig:
    """How bright pixels are counted and which frames are kept for sub-frame estimation."""

    # Fraction of white a channel must reach to count as bright.  0.9: well above what auto
    # exposure leaves in a normally exposed scene, reached by any flash that is seen at all.
    level_fraction: float = 0.9
    # A pixel is also lit when it rises this fraction of white above the frames around it (both
    # its past and its future minimum over ``rise_window_s``).  0.08 of white (20 levels in 8 bit)
    # is ten times 8-bit sensor noise and a fifth of what a flash that is seen at all adds.  0
    # counts near-white pixels only.
    rise_fraction: float = 0.08
    # Seconds of frames before and after that the rise is measured against.  Longer than the
    # longest flash (events.max_duration_s, 0.5 s): a flash is over inside the window after it,
    # so its pixels rise; a light that stays on is not.
    rise_window_s: float = 0.6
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
        if not 0.0 <= self.rise_fraction < 1.0:
            raise ValueError(f"rise_fraction must be in [0, 1) (0: near-white pixels only), got {self.rise_fraction}")
        if self.rise_window_s <= 0:
            raise ValueError(f"rise_window_s must be > 0, got {self.rise_window_s}")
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
        fraction: (N,) fraction of pixels that are bright (near white) in each frame.
        risen: (N,) fraction of pixels not bright that rose above the frames around, minus those
            that fell as far (0 where the rise is off); see :func:`_lit_fractions`.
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
    risen: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.fraction)


def measure_stream(source, config: BrightnessConfig | None = None, keep_rise_fraction: float = 0.025,
                   progress: bool = False, keep_risen_fraction: float = 0.075) -> BrightnessTrace:
    """Fraction of lit pixels (near white, or risen above the frames around; see the module doc)
    in every frame of ``source`` (a :class:`hcap.io.FrameSource`).

    Frame times come from the source (its timestamps, else index / fps); a source with neither
    is an :class:`InputError`.  A frame whose bright fraction rises ``keep_rise_fraction`` above
    the median of the past ``online_baseline_s`` (or its risen fraction ``keep_risen_fraction``)
    is a candidate flash, and it and its neighbours
    are kept for sub-frame timing (:func:`hcap.sync.synchronize` passes half the detection
    threshold, so every frame the detector accepts later was kept).
    """
    cfg = config or BrightnessConfig()
    path = str(getattr(source, "path", "<frames>"))
    fps = source.measured_fps() if hasattr(source, "measured_fps") else getattr(source, "fps", None)
    if not fps or not np.isfinite(fps) or fps <= 0:
        raise InputError(path, "frame rate unknown: give the frame rate (--fps) or a timestamps CSV")
    window = max(3, int(round(cfg.online_baseline_s * fps)))
    rise_frames = max(1, int(round(cfg.rise_window_s * fps))) if cfg.rise_fraction > 0 else 0
    # Raw frames in hand: the rise window after the frame being counted, and keep_before before it.
    raw: collections.deque[tuple[int, np.ndarray]] = collections.deque(maxlen=rise_frames + cfg.keep_before + 1)
    small: collections.deque[np.ndarray] = collections.deque(maxlen=2 * rise_frames + 1)
    means: collections.deque[float] = collections.deque(maxlen=2 * rise_frames + 1)
    history: collections.deque[float] = collections.deque(maxlen=window)
    history_r: collections.deque[float] = collections.deque(maxlen=window)
    risens: list[float] = []
    kept: dict[int, np.ndarray] = {}
    keep_until = -1
    fractions: list[float] = []
    times: list[float] = []
    level = white = None
    shape = None
    step = 1
    total = len(source) if hasattr(source, "__len__") else None

    def count(c: int) -> None:
        # Frame c's lit fraction, once the frames after it (or the end of the stream) are in hand.
        nonlocal keep_until
        pos = len(small) - 1 - (n_seen - 1 - c)
        f, r = _lit_fractions(small, means, pos, rise_frames, level, cfg.rise_fraction * white)
        candidate = history and (f - sorted(history)[len(history) // 2] > keep_rise_fraction
                                 or r - sorted(history_r)[len(history_r) // 2] > keep_risen_fraction)
        if candidate and len(kept) < cfg.max_kept_frames:
            for j, im in raw:
                if c - cfg.keep_before <= j <= c + cfg.keep_after:
                    kept.setdefault(j, im)
            keep_until = max(keep_until, c + cfg.keep_after)
        history.append(f)
        history_r.append(r)
        fractions.append(f)
        risens.append(r)

    n_seen = 0
    # disable=None: a progress bar only when stderr is a terminal (logs and CI stay clean).
    for frame in tqdm(source, total=total, desc=f"lit pixels {getattr(source, 'path', '')}", unit="frame",
                      disable=None if progress else True, leave=False):
        img = frame.image
        if shape is None:
            shape, white = img.shape, (cfg.white or white_level(img.dtype))
            level = cfg.level_fraction * white
            step = max(1, img.shape[1] // 320)   # a 320-px grid: the same fractions, a quarter of the work
        elif img.shape != shape:
            raise InputError(path, f"frame {frame.index} is {img.shape}, earlier frames were {shape}")
        if frame.index <= keep_until and len(kept) < cfg.max_kept_frames:
            kept[frame.index] = img
        raw.append((frame.index, img))
        small.append(brightness_image(img[::step, ::step]))
        means.append(float(cv2.mean(small[-1])[0]))
        t = frame.time_s if frame.time_s is not None else frame.index / fps
        times.append(float(t))
        n_seen += 1
        if n_seen > rise_frames:
            count(n_seen - 1 - rise_frames)
    if not n_seen:
        raise InputError(path, "no frames")
    for c in range(max(0, n_seen - rise_frames), n_seen):
        count(c)
    if len(kept) >= cfg.max_kept_frames:
        log.warning("%s: more than %d frames near candidate flashes; later events use count-based timing",
                    path, cfg.max_kept_frames)
    time_s = np.asarray(times)
    period = float(np.median(np.diff(time_s))) if len(time_s) > 1 else 1.0 / fps
    n_pixels = int(small[0].size)
    return BrightnessTrace(path, time_s, np.asarray(fractions), n_pixels, float(level), float(white),
                           float(fps), period, kept, np.asarray(risens))


def _lit_fractions(small, means, pos: int, rise_frames: int, level: float, rise: float) -> tuple[float, float]:
    """Bright and risen fractions of ``small[pos]`` (brightness images of consecutive frames,
    ``means`` their mean brightness).

    Bright: at or above ``level``.  Risen: not bright, and ``rise`` above both a typical frame of
    the ``rise_frames`` before and one of those after, minus the pixels that fell as far below
    both: light that comes only adds, while motion and scene changes move brightness about (in
    ``Megamind_bugy.avi`` a frame of motion rises 19 % of its pixels and lowers 18 %; the injected
    card rises 37 % and lowers 0.1 %).  The typical frame of a window is the one whose mean
    brightness is nearest the window's median: not a frame lit by the flash (fewer than half the
    window), and not one that auto exposure darkened after a flash (a per-pixel minimum would
    take those, and a frame between two flashes would then rise above both).
    """
    b = small[pos]
    bright = b >= level
    n = b.size
    n_bright = int(np.count_nonzero(bright))
    refs = []
    if rise_frames and rise > 0:
        for lo, hi in ((max(0, pos - rise_frames), pos), (pos + 1, min(len(small), pos + rise_frames + 1))):
            if hi > lo:
                m = np.array([means[k] for k in range(lo, hi)])
                refs.append(small[lo + int(np.argmin(np.abs(m - np.median(m))))])
    if not refs:
        return n_bright / n, 0.0
    hi_ref, lo_ref = (refs[0], refs[0]) if len(refs) == 1 else (np.maximum(*refs), np.minimum(*refs))
    risen = int(np.count_nonzero((b - hi_ref >= rise) & ~bright))
    fallen = int(np.count_nonzero(lo_ref - b >= rise))
    return n_bright / n, max(0, risen - fallen) / n
