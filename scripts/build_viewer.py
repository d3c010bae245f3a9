"""Build ``hcap/assets/viewer/``: the three.js files report.html's 3D view runs on, from three's npm release.

    python scripts/build_viewer.py [--version 0.160.1] [--out hcap/assets/viewer]

Needs ``npm`` (it runs ``npm pack three@VERSION`` in a temporary folder: the registry's tarball, no
build step).  Kept: ``build/three.module.min.js`` (one self-contained ES module; releases after r160
split it in two), ``GLTFLoader.js``, ``OrbitControls.js``, ``BufferGeometryUtils.js`` (GLTFLoader
imports it) and three's MIT ``LICENSE``.  The one relative import (GLTFLoader's
``'../utils/BufferGeometryUtils.js'``) is rewritten to the bare name ``three/addons/utils/BufferGeometryUtils.js``
so the report can resolve every module through one import map of ``data:`` URLs (a page opened from
disk may load no module by URL).  ``VERSION.json`` records the version and each file's SHA-256.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import subprocess
import tarfile
import tempfile
from pathlib import Path

FILES = {
    "package/build/three.module.min.js": "three.module.min.js",
    "package/examples/jsm/loaders/GLTFLoader.js": "GLTFLoader.js",
    "package/examples/jsm/controls/OrbitControls.js": "OrbitControls.js",
    "package/examples/jsm/utils/BufferGeometryUtils.js": "BufferGeometryUtils.js",
    "package/LICENSE": "LICENSE",
}
REWRITES = {"GLTFLoader.js": [("'../utils/BufferGeometryUtils.js'", "'three/addons/utils/BufferGeometryUtils.js'")]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--version", default="0.160.1")
    ap.add_argument("--out", default=str(Path(__file__).resolve().parents[1] / "hcap/assets/viewer"))
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        subprocess.run(["npm", "pack", f"three@{args.version}", "--silent"], cwd=tmp, check=True, capture_output=True)
        tgz = next(Path(tmp).glob("three-*.tgz"))
        with tarfile.open(tgz) as tar:
            for member, name in FILES.items():
                src = tar.extractfile(member)
                if src is None:
                    raise SystemExit(f"{tgz.name}: {member} missing")
                text = src.read().decode("utf-8")
                for old, new in REWRITES.get(name, []):
                    if old not in text:
                        raise SystemExit(f"{member}: expected import {old} not found")
                    text = text.replace(old, new)
                (out / name).write_text(text, encoding="utf-8")
    record = {"package": "three", "version": args.version, "license": "MIT (LICENSE, kept verbatim)",
              "source": f"npm pack three@{args.version}", "rewritten": {k: [o for o, _ in v] for k, v in REWRITES.items()},
              "sha256": {name: hashlib.sha256((out / name).read_bytes()).hexdigest() for name in FILES.values()}}
    (out / "VERSION.json").write_text(json.dumps(record, indent=2) + "\n")
    print(f"{out}: three {args.version}, {sum((out / n).stat().st_size for n in FILES.values()) / 1e3:.0f} kB")


if __name__ == "__main__":
    main()
