"""Video files written by hcap: complete under their name or absent.

The codec follows the name: ``.webm`` is VP8 in WebM (what every browser plays; OpenCV's FFmpeg
build here has no H.264 encoder), ``.avi`` Motion-JPEG.
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

FOURCC = {".webm": "VP80", ".avi": "MJPG"}


class AtomicVideoWriter:
    """A video written to a temporary name and renamed when complete."""

    def __init__(self, path: Path, fps: float, size: tuple[int, int], quality: int):
        self.path = Path(path)
        code = FOURCC.get(self.path.suffix.lower())
        if code is None:
            raise ValueError(f"{path}: no video codec for {self.path.suffix!r} (use {', '.join(FOURCC)})")
        self.tmp = self.path.with_name(f".{self.path.stem}.partial{self.path.suffix}")
        self.writer = cv2.VideoWriter(str(self.tmp), cv2.VideoWriter_fourcc(*code), fps, size)
        if not self.writer.isOpened():
            raise OSError(f"cannot open a video writer for {path}")
        self.writer.set(cv2.VIDEOWRITER_PROP_QUALITY, quality)

    def write(self, img: np.ndarray) -> None:
        self.writer.write(img)

    def close(self) -> None:
        self.writer.release()
        os.replace(self.tmp, self.path)
