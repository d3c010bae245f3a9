"""``hcap body synth | fit-prior | import``: synthetic depth, the pose prior, a user's own body."""

from __future__ import annotations

import json
import logging
from dataclasses import replace

from hcap.body.prior import fit_prior_from_bvh
from hcap.body.skinning import import_body
from hcap.camera import read_json
from hcap.cli._outputs import writes
from hcap.config import load_config
from hcap.errors import InputError
from hcap.synthetic.depth import SynthConfig, synthesize

log = logging.getLogger("hcap.body")


def _joint_map(path):
    """A joint map JSON {"body joint": "source joint"} or None."""
    if path is None:
        return None

    d = read_json(path)
    if not all(isinstance(k, str) and isinstance(v, str) for k, v in d.items()):
        raise InputError(path, "a joint map is a JSON object of body joint name -> BVH joint name")
    return d


@writes(dirs=("out",))
def _synth(args) -> int:
    cfg = load_config(SynthConfig, args.config, section="synth") if args.config else SynthConfig()
    over = {k: v for k, v in (("size", args.size), ("fps", args.fps), ("start", args.start), ("seed", args.seed))
            if v is not None}
    cfg = replace(cfg, **over)
    if cfg.fps <= 0:
        raise InputError("--fps", f"must be positive, got {cfg.fps}")
    summary = synthesize(args.motion, args.out, frames=args.frames, config=cfg, joint_map=_joint_map(args.joint_map))
    print(json.dumps(summary))
    return 0


@writes(files=("out",))
def _fit_prior(args) -> int:
    prior = fit_prior_from_bvh(args.bvh, body=args.body, fps=args.fps)
    prior.save(args.out)
    print(json.dumps({"out": args.out, "frames": int(prior.num_samples), "dims": int(prior.mean.shape[0])}))
    return 0


@writes(files=("out",))
def _import(args) -> int:
    body, report = import_body(args.mesh, args.skeleton, scale=args.scale)
    body.save(args.out)
    print(json.dumps({"out": args.out, **report}))
    return 0
