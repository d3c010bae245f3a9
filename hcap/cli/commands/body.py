"""The arguments of ``hcap body ...``: the body model, motion data and the prior (``body_model``), depth
tracking (``body_track``), scans (``body_scan``)."""

from __future__ import annotations

from hcap.cli.commands import body_model, body_scan, body_track


def register(sub) -> None:
    p = sub.add_parser("body", help="body model, motion data, pose prior and depth tracking",
                       description="Body capture from depth: skinned body model, BVH, pose prior, tracking.")
    body_sub = p.add_subparsers(dest="body_command", metavar="BODY_COMMAND")
    body_sub.required = True
    body_model.register(body_sub)
    body_track.register(body_sub)
    body_scan.register(body_sub)
