"""Video files written by hcap: complete under their name or absent."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

class AtomicVideoWriter:
    """An MJPG AVI written to a temporary name and renamed when complete (H.264 is unavailable)."""

    def __init__(self, path: Path, fps: float, size: tuple[int, int], quality: int):
        self.path = path
        self.tmp = path.with_name(f".{path.stem}.partial{path.suffix}")
        self.writer = cv2.VideoWriter(str(self.tmp), cv2.VideoWriter_fourcc(*"MJPG"), fps, size)
        if not self.writer.isOpened():
            raise OSError(f"cannot open a video writer for {path}")
        self.writer.set(cv2.VIDEOWRITER_PROP_QUALITY, quality)

    def write(self, img: np.ndarray) -> None:
        self.writer.write(img)

    def close(self) -> None:
        self.writer.release()
        os.replace(self.tmp, self.path)
