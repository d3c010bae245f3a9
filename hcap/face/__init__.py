"""The face half: the bilinear face model, its per-frame fit, and the 2D landmark detector.

Names are imported lazily so ``import hcap.face`` stays cheap (onnxruntime and the model assets are
loaded only when used).
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    # model and builders (hcap.face.model, hcap.face.builders)
    "BilinearFaceModel": "hcap.face.model",
    "load_face_model": "hcap.face.sources",
    # fitting (hcap.face.fitting)
    "fit": "hcap.face.fitting",
    # landmarks (hcap.face.landmarks)
    "LandmarkDetector": "hcap.face.landmarks",
}


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'hcap.face' has no attribute {name!r}")


def __dir__():
    return sorted(list(globals()) + list(_EXPORTS))
