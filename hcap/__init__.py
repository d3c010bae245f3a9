"""hcap: markerless, synchronized body and face capture with a hybrid camera rig.

A Kinect-style depth camera (wide view, low resolution) captures the body; a long-focus colour
camera captures the face.  The library aligns the two in time (light flashes) and in space
(chessboard calibration), fits a bilinear face model to 2D landmarks, fits a skinned body to depth,
and merges the head rotation from the face camera into the body.
"""

from hcap.errors import HcapError, InputError

__version__ = "0.1.0"
__all__ = ["HcapError", "InputError", "__version__"]
