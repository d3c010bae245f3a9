"""A simulated take for the expression solver's tests: the demo session's expressions on a turning head,
seen by the demo's long-focus camera, with landmark noise and one outlier a frame."""

from __future__ import annotations

import math

import numpy as np
import torch

from hcap.camera import Camera
from hcap.face.fitting import rodrigues
from hcap.synthetic.session import SimConfig, build_world

FACE_RIG = Camera.from_focal(5600.0, (640, 480))        # the demo's long-focus framing: a ~280 px face at 2.8 m


def simulated_expression_take(model, noise_px: float, seed: int, frames: int = 90):
    """(w_id, landmarks, translation priors, true blendshapes) of ``frames`` frames of the simulated
    session's expressions (hcap.synthetic: jaw, mouth corners, stretch, lips, brows, blinks; the other
    channels 0) on a turning head, ``noise_px`` landmark noise, and one landmark a frame thrown 40 px
    off (a detector's outlier)."""
    world = build_world(SimConfig(), face=model)
    t = np.arange(frames) / 30.0
    truth = world.blendshapes(t)
    w_exp = world.w_exp(truth)
    w_id = torch.tensor(world.w_id, dtype=torch.float32)
    rng = np.random.default_rng(seed)
    lms, priors = [], []
    for i in range(len(t)):
        r = torch.tensor([0.15 * np.sin(2 * t[i]), 0.3 * np.sin(2.7 * t[i]), 0.05 * np.sin(t[i])], dtype=torch.float32)
        T = torch.tensor([0.01, -0.01, 2.8], dtype=torch.float32)
        P = model.landmarks(w_id, torch.tensor(w_exp[i], dtype=torch.float32))[0] @ rodrigues(r).T + T
        lm = FACE_RIG.project(P.double().numpy()) + rng.normal(0, noise_px, (68, 2))
        lm[rng.integers(17, 68)] += rng.normal(0, 1, 2) / math.sqrt(2) * 40
        lms.append(lm)
        priors.append(T.double().numpy() + rng.normal(0, 0.002, 3))
    return w_id, lms, priors, truth
