"""The body half: skinned body model, motion data (BVH), pose prior, depth preprocessing, tracking.

Names are imported lazily so ``import hcap.body`` stays cheap.
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "SkinnedBody": "hcap.body.model",
}


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'hcap.body' has no attribute {name!r}")


def __dir__():
    return sorted(list(globals()) + list(_EXPORTS))
