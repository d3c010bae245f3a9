"""Frame sources: a video file, a folder of images, a folder of uint16 depth images.

Each source iterates :class:`Frame` records ``(index, time_s, image)``.  Times come from a
per-frame timestamp CSV when given (cameras with irregular or measured timing), else from
``index / fps``.  A frame that cannot be decoded raises :class:`~hcap.errors.InputError` naming the
file and the frame index: a capture with a silently missing frame would drift out of sync.
"""

from __future__ import annotations

import contextlib
import csv
import logging
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from hcap.errors import InputError

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm")
VIDEO_SUFFIXES = (".avi", ".mp4", ".mov", ".mkv", ".m4v", ".webm", ".mpg", ".mpeg", ".wmv")


@dataclass
class Frame:
    """One frame: its 0-based index in the stream, its time in seconds (or None), and the image."""

    index: int
    time_s: float | None
    image: np.ndarray


MAX_TIMESTAMPS_BYTES = 64 * 1024 * 1024   # ~3 million rows: days of frames


def read_timestamps_csv(path: str | os.PathLike) -> np.ndarray:
    """Read per-frame timestamps (seconds) from a CSV file.

    Accepted layouts: one number per line; or a header with a column named ``t_s``, ``time_s``,
    ``timestamp_s`` (seconds), ``timestamp_ms`` / ``t_ms`` (milliseconds) or ``timestamp_us``
    (microseconds).  Times must increase strictly.
    """
    p = Path(path)
    if not p.is_file():
        raise InputError(p, "timestamp file not found")
    if p.stat().st_size > MAX_TIMESTAMPS_BYTES:
        raise InputError(p, f"too large for a timestamp file ({p.stat().st_size / 2**20:.0f} MiB)")
    try:
        rows = [r for r in csv.reader(p.read_text().splitlines()) if r and any(c.strip() for c in r)]
    except (UnicodeDecodeError, csv.Error):
        raise InputError(p, "not a timestamp CSV (not text, or not CSV)") from None
    if not rows:
        raise InputError(p, "timestamp file is empty")
    scale = {"t_s": 1.0, "time_s": 1.0, "timestamp_s": 1.0, "timestamp": 1.0, "time": 1.0,
             "t_ms": 1e-3, "time_ms": 1e-3, "timestamp_ms": 1e-3, "timestamp_us": 1e-6, "t_us": 1e-6}
    header = [c.strip().lower() for c in rows[0]]
    col, factor = 0, 1.0
    if not _is_number(header[0]) or len(header) > 1 and not _is_number(header[-1]):
        names = [h for h in header if h in scale]
        if not names:
            # (the header is not echoed: a path given by mistake must not print that file's first line)
            raise InputError(p, f"no time column in its first line (expected numbers or a header naming one of "
                                f"{', '.join(sorted(scale))})")
        col, factor = header.index(names[0]), scale[names[0]]
        rows = rows[1:]
    try:
        t = np.array([float(r[col]) for r in rows], dtype=np.float64) * factor
    except (ValueError, IndexError):
        raise InputError(p, "timestamps must be numbers, one row per frame") from None
    if not len(t):
        raise InputError(p, "no timestamps after its header")
    if not np.all(np.isfinite(t)):
        raise InputError(p, "timestamps contain NaN or infinity")
    bad = np.flatnonzero(np.diff(t) <= 0)
    if bad.size:
        raise InputError(p, f"timestamps must increase; row {int(bad[0]) + 1} to {int(bad[0]) + 2} does not")
    return t


def _is_number(s: str) -> bool:
    try:
        float(s)
        return True
    except ValueError:
        return False


class FrameSource:
    """Base class: a finite, re-iterable stream of frames with a known or measured rate."""

    path: Path
    fps: float | None
    timestamps: np.ndarray | None

    def __len__(self) -> int:  # pragma: no cover - abstract
        raise NotImplementedError

    def __iter__(self) -> Iterator[Frame]:  # pragma: no cover - abstract
        raise NotImplementedError

    def time_of(self, index: int) -> float | None:
        if self.timestamps is not None:
            return float(self.timestamps[index])
        if self.fps:
            return index / self.fps
        return None

    def _check_timestamps(self, n: int) -> None:
        if self.timestamps is not None and len(self.timestamps) < n:
            raise _TooFewTimestamps(self.path, f"{n} frames but only {len(self.timestamps)} timestamps")

    def measured_fps(self) -> float | None:
        """Frame rate from the timestamps (median interval), else the declared rate."""
        if self.timestamps is not None and len(self.timestamps) > 1:
            return float(1.0 / np.median(np.diff(self.timestamps)))
        return self.fps


class VideoFile(FrameSource):
    """A video decoded by OpenCV (BGR uint8 frames)."""

    def __init__(self, path: str | os.PathLike, fps: float | None = None, timestamps: np.ndarray | None = None, gray: bool = False):
        self.path = Path(path)
        if not self.path.is_file():
            raise InputError(self.path, "video file not found")
        cap = cv2.VideoCapture(str(self.path))
        if not cap.isOpened():
            raise InputError(self.path, "cannot be opened as a video")
        self._count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        declared = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
        self.size = (int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)))
        cap.release()
        self.declared_fps = declared if declared > 0 else None
        self.fps = fps or self.declared_fps
        self.timestamps = timestamps
        self.gray = gray

    def __len__(self) -> int:
        return self._count

    def __iter__(self) -> Iterator[Frame]:
        cap = cv2.VideoCapture(str(self.path))
        i = 0
        try:
            while True:
                ok, img = cap.read()
                if not ok:
                    # End of stream, or a frame the decoder cannot read?  Try to skip past it: if
                    # anything follows, the frame is corrupt and must be reported, not dropped.
                    if self._count and i < self._count - 1 and cap.grab():
                        raise InputError(self.path, f"frame {i} could not be decoded")
                    break
                if self.timestamps is not None and i >= len(self.timestamps):
                    raise InputError(self.path, f"more frames than timestamps ({len(self.timestamps)})")
                if self.gray:
                    img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
                yield Frame(i, self.time_of(i), img)
                i += 1
        finally:
            cap.release()
        if i == 0:
            raise InputError(self.path, "video has no decodable frames")


class ImageFolder(FrameSource):
    """A folder of images (or an explicit list of files), in sorted file-name order."""

    def __init__(
        self,
        path: str | os.PathLike | list,
        fps: float | None = None,
        timestamps: np.ndarray | None = None,
        flags: int | None = None,
    ):
        if isinstance(path, (list, tuple)):
            self.files = [Path(p) for p in path]
            self.path = self.files[0].parent if self.files else Path(".")
        else:
            self.path = Path(path)
            if not self.path.is_dir():
                raise InputError(self.path, "folder not found")
            self.files = sorted(p for p in self.path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not self.files:
            raise InputError(self.path, f"no images ({', '.join(IMAGE_SUFFIXES)}) found")
        self.fps = fps
        self.timestamps = timestamps
        self._check_timestamps(len(self.files))
        self.flags = cv2.IMREAD_COLOR if flags is None else flags

    def __len__(self) -> int:
        return len(self.files)

    def read(self, index: int) -> np.ndarray:
        f = self.files[index]
        img = cv2.imread(str(f), self.flags)
        if img is None:
            raise InputError(f, f"frame {index} could not be decoded")
        return img

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self.files)):
            yield Frame(i, self.time_of(i), self.read(i))


def read_raw_depth(path: str | os.PathLike, index: int | None = None) -> np.ndarray:
    """One depth image as stored: single channel, in the sensor's own units (no conversion).

    Raises InputError naming the file (and the frame ``index``, if given) when it cannot be decoded
    or has several channels (a colour image among the depth files).
    """
    what = "depth image" if index is None else f"depth frame {index}"
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError(path, f"{what} could not be decoded")
    if img.ndim == 3:
        raise InputError(path, f"{what} has {img.shape[2]} channels; a depth image has one "
                               "(is it a colour image among the depth files?)")
    return img


class DepthFolder(ImageFolder):
    """A folder of single-channel uint16 depth images; frames come out as float32 metres.

    Args:
        scale_m: metres per depth unit (0.001 for millimetre PNGs, the Kinect/RealSense default).
        Zero pixels mean "no reading" and stay 0.
    """

    def __init__(self, path, scale_m: float = 0.001, fps: float | None = None, timestamps=None):
        super().__init__(path, fps=fps, timestamps=timestamps, flags=cv2.IMREAD_UNCHANGED)
        if not scale_m > 0:
            raise InputError(str(self.path), f"depth scale must be positive, got {scale_m}")
        self.scale_m = float(scale_m)

    def read_raw(self, index: int) -> np.ndarray:
        """Frame ``index`` as stored (depth units, not metres): what :func:`hcap.body.depth.segment_person` takes."""
        return read_raw_depth(self.files[index], index)

    def read(self, index: int) -> np.ndarray:
        raw = self.read_raw(index)
        f = self.files[index]
        if raw.dtype != np.uint16:
            if np.issubdtype(raw.dtype, np.floating):
                raise InputError(f, f"depth frame {index} is {raw.dtype} (metres?); hcap reads uint16 depth units, "
                                    "convert with (depth_m * 1000).astype(uint16) and scale 0.001")
            raise InputError(f, f"depth frame {index} is {raw.dtype}; expected uint16 depth units")
        return raw.astype(np.float32) * np.float32(self.scale_m)


def open_frames(path: str | os.PathLike, fps: float | None = None, timestamps: str | os.PathLike | None = None, gray: bool = False) -> FrameSource:
    """Open a recording: a video file or a folder of images.

    Args:
        path: video file or image folder.
        fps: frame rate, overriding the video's declared rate (needed for image folders without timestamps).
        timestamps: optional CSV of per-frame times in seconds (see :func:`read_timestamps_csv`).
        gray: deliver single-channel frames.
    """
    p = Path(path)
    ts = read_timestamps_csv(timestamps) if timestamps else None
    with _naming_timestamps(timestamps):
        if p.is_dir():
            return ImageFolder(p, fps=fps, timestamps=ts, flags=cv2.IMREAD_GRAYSCALE if gray else cv2.IMREAD_COLOR)
        if not p.exists():
            raise InputError(p, "not found")
        if p.suffix.lower() in IMAGE_SUFFIXES:
            raise InputError(p, "is a single image; give a video file or a folder of images")
        return VideoFile(p, fps=fps, timestamps=ts, gray=gray)


def open_depth(path: str | os.PathLike, scale_m: float = 0.001, fps: float | None = None, timestamps: str | os.PathLike | None = None) -> DepthFolder:
    """Open a folder of uint16 depth images (millimetres by default)."""
    ts = read_timestamps_csv(timestamps) if timestamps else None
    with _naming_timestamps(timestamps):
        return DepthFolder(path, scale_m=scale_m, fps=fps, timestamps=ts)


class _TooFewTimestamps(InputError):
    """A timestamp file with fewer rows than its recording has frames."""


@contextlib.contextmanager
def _naming_timestamps(timestamps):
    """Too few timestamps are the timestamp file's fault: the error names it (and the recording)."""
    try:
        yield
    except _TooFewTimestamps as exc:
        raise InputError(timestamps, f"{exc.problem} in {exc.source}") from None


class FaceFrames:
    """Random-ish access to a face recording for non-decreasing frame indices (decodes forward)."""

    def __init__(self, source):
        self.source = source
        self._it = iter(source)
        self._frame = None

    def __len__(self) -> int:
        return len(self.source)

    def get(self, index: int):
        """The image of frame ``index`` (None outside the recording)."""
        if index < 0 or index >= len(self.source):
            return None
        if self._frame is not None and self._frame.index > index:
            self._it = iter(self.source)  # went back (resume): start again
            self._frame = None
        while self._frame is None or self._frame.index < index:
            try:
                self._frame = next(self._it)
            except StopIteration:
                return None
        return self._frame.image


def list_depth_files(depth_dir: str | os.PathLike, pattern: str = "*") -> list[Path]:
    """Depth images in a folder matching ``pattern``, in sorted name order.

    Raises:
        InputError: the folder is missing or holds no matching images.
    """
    d = Path(depth_dir)
    if not d.is_dir():
        raise InputError(d, "depth folder not found")
    files = sorted(p for p in d.glob(pattern) if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        raise InputError(d, f"no depth images matching {pattern!r} ({', '.join(IMAGE_SUFFIXES)})")
    return files
