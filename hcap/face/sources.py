"""Face models by name: the shipped default, a saved model, or one built from a face data set."""

from __future__ import annotations

import os

from hcap.face.builders import build_facewarehouse, build_ict
from hcap.face.model import BilinearFaceModel


def load_face_model(spec: str | os.PathLike = "default") -> BilinearFaceModel:
    """``"default"`` (the shipped MakeHuman model), ``"ict:PATH"`` (an ICT-FaceKit folder or its
    compact npz), ``"facewarehouse:PATH"`` (a FaceWarehouse-layout folder), or a model ``.npz`` saved
    by :meth:`BilinearFaceModel.save`.

    Raises:
        InputError: a missing or malformed model or data set, naming the file.
    """
    s = os.fspath(spec)
    if s.startswith("ict:"):
        return build_ict(s[4:])
    if s.startswith("facewarehouse:"):
        return build_facewarehouse(s[len("facewarehouse:"):])
    return BilinearFaceModel.load(s)
