"""Reading recordings (videos, image folders, depth folders) and writing outputs atomically."""

from hcap.io.arrays import read_npy, read_npz
from hcap.io.atomic import atomic_path, write_bytes_atomic, write_text_atomic, save_npz_atomic
from hcap.io.frames import (
    DepthFolder,
    FrameSource,
    ImageFolder,
    VideoFile,
    open_depth,
    open_frames,
    read_raw_depth,
    read_timestamps_csv,
)

__all__ = [
    "read_npz",
    "read_npy",
    "atomic_path",
    "write_bytes_atomic",
    "write_text_atomic",
    "save_npz_atomic",
    "FrameSource",
    "VideoFile",
    "ImageFolder",
    "DepthFolder",
    "open_frames",
    "open_depth",
    "read_raw_depth",
    "read_timestamps_csv",
]
