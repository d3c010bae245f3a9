"""Build ``hcap/assets/motion_demo.bvh``: the short motion clip ``hcap simulate`` and ``hcap demo`` use.

Source: CMU Graphics Lab Motion Capture Database, subject 01 trial 01, on the 31-joint
"MotionBuilder-friendly" skeleton (``../shared/data/mocap/cmu_mb/fairmotion_01_01.bvh``, 120 fps).
CMU's terms: the data is free for any use.  We keep its first 3 s of motion (source frames 1-361: the
subject faces one way, turning less than 8 degrees, and steps 0.8 m forward) resampled to 30 fps by
taking every 4th frame.  Source frame 0 is the converter's T-pose, not motion: kept, it made the
simulated person jump from a T-pose into the clip's first pose in 1/30 s (the hands 55-59 cm).

    python scripts/build_motion_demo.py [--src PATH] [--out hcap/assets/motion_demo.bvh]
"""

from __future__ import annotations

import argparse
from pathlib import Path

from hcap._shared import shared_data_dir
from hcap.body.bvh import read_bvh, write_bvh

START, STOP, STEP = 1, 361, 4  # 3 s after the T-pose frame 0; 120 fps / 4 = 30 fps


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--src", default=str(shared_data_dir() / "mocap/cmu_mb/fairmotion_01_01.bvh"))
    ap.add_argument("--out", default=str(Path(__file__).resolve().parents[1] / "hcap/assets/motion_demo.bvh"))
    args = ap.parse_args()
    clip = read_bvh(args.src).frames(START, STOP, STEP)
    write_bvh(args.out, clip)
    print(f"{args.out}: {clip.num_frames} frames at {clip.fps:.2f} fps from {args.src}")


if __name__ == "__main__":
    main()
