"""Open a capture's outputs in the clients people use and print what each one sees (JSON).

    python benchmarks/check_clients.py OUT --npm DIR [--skip blender,three]

``OUT`` is a capture folder (``capture.glb``, ``capture.bvh``, ``*_overlay.webm``).  ``DIR`` holds
``node_modules/gltf-validator`` and ``node_modules/three`` (``npm install gltf-validator three`` in a
scratch folder outside the repository).  Clients: Khronos glTF-Validator (errors, warnings), trimesh
(the rest mesh's bounds), Blender (``blender``, Debian's 3.4: its BVH importer's ``open(.., 'rU')`` and
its glTF importer's ``np.bool`` are patched at load, here only), three.js's GLTFLoader and BVHLoader
and the overlay videos in headless Chromium (``chromium``), through a server on 127.0.0.1.
Figures: the lowest point per frame (mesh vertices for the glb, joints for the BVH), the root at
frame 0, bone / shape-key / key counts, the videos' decoded size and duration.
"""

from __future__ import annotations

import argparse
import html
import http.server
import json
import struct
import subprocess
import sys
import tempfile
import threading
from pathlib import Path

BLENDER_SCRIPT = r'''
import builtins, json, sys
import numpy as np
np.bool = bool                      # Debian Blender 3.4's glTF importer under numpy >= 1.24
_open = builtins.open
def _open_rU(file, mode="r", *a, **k):
    return _open(file, mode.replace("U", ""), *a, **k)   # its BVH importer's open(..., 'rU')
builtins.open = _open_rU
import bpy
glb, bvh, fps, out = sys.argv[sys.argv.index("--") + 1:]
res = {}
def clear():
    bpy.ops.wm.read_factory_settings(use_empty=True)
clear()
bpy.ops.import_anim.bvh(filepath=bvh, update_scene_fps=True, update_scene_duration=True, axis_forward="-Z", axis_up="Y")
sc = bpy.context.scene
arm = [o for o in sc.objects if o.type == "ARMATURE"][0]
f0, f1 = (int(round(x)) for x in arm.animation_data.action.frame_range)
low, root0 = [], None
for f in range(f0, f1 + 1):
    sc.frame_set(f)
    heads = [arm.matrix_world @ b.head for b in arm.pose.bones]
    low.append(min(h.z for h in heads))
    if root0 is None:
        root0 = list(arm.matrix_world @ arm.pose.bones[0].head)
res["bvh"] = {"bones": len(arm.pose.bones), "fps": sc.render.fps / sc.render.fps_base, "frames": f1 - f0 + 1,
              "lowest_joint_m_min": min(low) / 100, "root_frame0_m": [v / 100 for v in root0]}
clear()
sc = bpy.context.scene
sc.render.fps = int(round(float(fps)))
bpy.ops.import_scene.gltf(filepath=glb)
sc = bpy.context.scene
meshes = [o for o in sc.objects if o.type == "MESH"]
arm = [o for o in sc.objects if o.type == "ARMATURE"][0]
keys = set()
for o in [arm] + meshes:
    ad = o.animation_data or (o.data.shape_keys.animation_data if o.type == "MESH" and o.data.shape_keys else None)
    for src in (o.animation_data, o.data.shape_keys.animation_data if o.type == "MESH" and o.data.shape_keys else None):
        if src and src.action:
            for fc in src.action.fcurves:
                keys.update(round(k.co[0], 4) for k in fc.keyframe_points)
sc.frame_start, sc.frame_end = int(min(keys)), int(max(keys))
low, root0 = [], None
dg = bpy.context.evaluated_depsgraph_get()
for f in range(sc.frame_start, sc.frame_end + 1):
    sc.frame_set(f)
    dg = bpy.context.evaluated_depsgraph_get()
    zs = []
    for m in meshes:
        ev = m.evaluated_get(dg)
        me = ev.to_mesh()
        zs.append(min((ev.matrix_world @ v.co).z for v in me.vertices))
        ev.to_mesh_clear()
    low.append(min(zs))
    if root0 is None:
        root0 = list(arm.matrix_world @ arm.pose.bones["Hips"].head)
sk = meshes[0].data.shape_keys
res["glb"] = {"meshes": len(meshes), "bones": len(arm.pose.bones), "shape_keys": len(sk.key_blocks) - 1 if sk else 0,
              "scene_fps_extra": sc.get("fps"), "keys_on_integer_frames": all(abs(k - round(k)) < 1e-3 for k in keys),
              "key_frames": [min(keys), max(keys)], "lowest_vertex_m_min": min(low), "lowest_vertex_m_max": max(low),
              "root_frame0_m": list(root0)}
json.dump(res, open(out, "w"))
'''

PAGE = r'''<!doctype html><html><head><meta charset="utf-8">
<script type="importmap">{"imports": {"three": "/three/build/three.module.js", "three/addons/": "/three/examples/jsm/"}}</script>
</head><body><pre id="out">running</pre><video id="v1" muted></video><video id="v2" muted></video>
<script type="module">
import * as THREE from 'three';
import { GLTFLoader } from 'three/addons/loaders/GLTFLoader.js';
import { BVHLoader } from 'three/addons/loaders/BVHLoader.js';
const res = {};
const fps = %(fps)s, F = %(frames)d;
try {
  const gltf = await new GLTFLoader().loadAsync('/out/capture.glb');
  const mixer = new THREE.AnimationMixer(gltf.scene);
  mixer.clipAction(gltf.animations[0]).play();
  let mesh = null; gltf.scene.traverse(o => { if (o.isSkinnedMesh) mesh = o; });
  const hips = gltf.scene.getObjectByName('Hips');
  const low = [], v = new THREE.Vector3(), n = mesh.geometry.attributes.position.count;
  let root0 = null;
  for (let k = 0; k < F; k++) {
    mixer.setTime(k / fps); gltf.scene.updateMatrixWorld(true);
    let m = Infinity;
    for (let i = 0; i < n; i++) { mesh.getVertexPosition(i, v); v.applyMatrix4(mesh.matrixWorld); if (v.y < m) m = v.y; }
    low.push(m);
    if (k === 0) root0 = hips.getWorldPosition(new THREE.Vector3()).toArray();
  }
  res.glb = {morph_targets: (mesh.morphTargetInfluences || []).length, bones: mesh.skeleton.bones.length,
             lowest_vertex_m_min: Math.min(...low), lowest_vertex_m_max: Math.max(...low), root_frame0_m: root0,
             clip_s: gltf.animations[0].duration, scene_extras: gltf.scene.userData};
  const bvh = new BVHLoader().parse(await (await fetch('/out/capture.bvh')).text());
  const root = bvh.skeleton.bones[0], group = new THREE.Group(); group.add(root);
  const mx = new THREE.AnimationMixer(root); mx.clipAction(bvh.clip).play();
  const lowj = []; let r0 = null;
  for (let k = 0; k < F; k++) {
    mx.setTime(k / fps); group.updateMatrixWorld(true);
    let m = Infinity;
    // joints only: BVHLoader makes a bone of each End Site too (the leaves)
    for (const b of bvh.skeleton.bones) { if (!b.children.length) continue; const p = b.getWorldPosition(new THREE.Vector3()); if (p.y < m) m = p.y; }
    lowj.push(m / 100);
    if (k === 0) r0 = root.getWorldPosition(new THREE.Vector3()).toArray().map(x => x / 100);
  }
  res.bvh = {bones: bvh.skeleton.bones.filter(b => b.children.length).length, lowest_joint_m_min: Math.min(...lowj), root_frame0_m: r0, clip_s: bvh.clip.duration};
  const vids = %(videos)s;
  res.videos = {};
  for (let i = 0; i < vids.length; i++) {
    const el = document.getElementById('v' + (i + 1));
    await new Promise((ok) => { el.onloadedmetadata = ok; el.onerror = ok; setTimeout(ok, 20000); el.src = '/out/' + vids[i]; });
    res.videos[vids[i]] = {width: el.videoWidth, height: el.videoHeight, duration_s: el.duration, error: el.error && el.error.code};
  }
} catch (e) { res.error = String(e && e.stack || e); }
document.getElementById('out').textContent = 'RESULT' + JSON.stringify(res);
</script></body></html>'''


def glb_json(path: Path) -> dict:
    data = path.read_bytes()
    n = struct.unpack_from("<I", data, 12)[0]
    return json.loads(data[20:20 + n])


def validator(glb: Path, npm: Path) -> dict:
    js = ("const fs=require('fs');const v=require('gltf-validator');"
          "v.validateBytes(new Uint8Array(fs.readFileSync(process.argv[1])),{maxIssues:50}).then(r=>"
          "console.log(JSON.stringify({errors:r.issues.numErrors,warnings:r.issues.numWarnings,infos:r.issues.numInfos,"
          "messages:r.issues.messages.slice(0,5)})))")
    p = subprocess.run(["node", "-e", js, str(glb)], cwd=npm, capture_output=True, text=True, check=True,
                       env={"NODE_PATH": str(npm / "node_modules"), "PATH": "/usr/bin:/bin"})
    return json.loads(p.stdout)


def trimesh_view(glb: Path) -> dict:
    import trimesh

    scene = trimesh.load(glb)
    lo, hi = scene.bounds
    return {"geometries": len(scene.geometry), "lowest_y_m": float(lo[1]), "height_m": float(hi[1] - lo[1]),
            "centre_xz_m": [float((lo[0] + hi[0]) / 2), float((lo[2] + hi[2]) / 2)]}


def blender_view(out: Path, fps: float) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        script = Path(tmp) / "check.py"
        script.write_text(BLENDER_SCRIPT)
        res = Path(tmp) / "res.json"
        subprocess.run(["blender", "-b", "--factory-startup", "--python", str(script), "--",
                        str(out / "capture.glb"), str(out / "capture.bvh"), str(fps), str(res)],
                       capture_output=True, text=True, timeout=900)
        return json.loads(res.read_text()) if res.is_file() else {"error": "blender wrote no result"}


def three_view(out: Path, npm: Path, fps: float, frames: int) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        (root / "three").symlink_to(npm / "node_modules" / "three")
        (root / "out").symlink_to(out.resolve())
        vids = sorted(p.name for p in out.glob("*_overlay.webm"))
        (root / "check.html").write_text(PAGE % {"fps": repr(float(fps)), "frames": frames, "videos": json.dumps(vids)})
        class Quiet(http.server.SimpleHTTPRequestHandler):
            def log_message(self, *a):
                pass

        handler = lambda *a, **k: Quiet(*a, directory=str(root), **k)  # noqa: E731
        httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
        threading.Thread(target=httpd.serve_forever, daemon=True).start()
        try:
            # Under --virtual-time-budget the page's timers run on virtual time, which can pass a
            # video's 20 s wait before its real load ends (seen on a loaded host, either video): such a
            # run is repeated, up to 3 runs, and the runs taken are reported.
            for attempt in range(1, 4):
                res = _chromium_page(root, httpd.server_address[1])
                vids_seen = res.get("videos", {}).values()
                if "error" not in res and all(v["width"] > 0 or v["error"] for v in vids_seen):
                    break
        finally:
            httpd.shutdown()
        res["chromium_runs"] = attempt
        return res


def _chromium_page(root: Path, port: int) -> dict:
    """The check page's result in headless Chromium (or {"error": ...})."""
    p = subprocess.run(["chromium", "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                        "--disable-component-update", "--no-first-run", f"--user-data-dir={root / 'profile'}",
                        "--virtual-time-budget=60000", "--dump-dom", f"http://127.0.0.1:{port}/check.html"],
                       capture_output=True, text=True, timeout=600)
    dom = p.stdout
    mark = '<pre id="out">RESULT'
    if mark not in dom:
        return {"error": "no result from the page", "stderr": p.stderr[-500:]}
    return json.loads(html.unescape(dom.split(mark, 1)[1].split("</pre>", 1)[0]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--npm", type=Path, required=True)
    ap.add_argument("--skip", default="")
    args = ap.parse_args()
    skip = set(filter(None, args.skip.split(",")))
    extras = glb_json(args.out / "capture.glb")["scenes"][0].get("extras", {})
    fps, frames = float(extras["fps"]), int(extras["frames"])
    res = {"validator": validator(args.out / "capture.glb", args.npm), "trimesh": trimesh_view(args.out / "capture.glb")}
    if "three" not in skip:
        res["three.js (Chromium)"] = three_view(args.out, args.npm, fps, frames)
    if "blender" not in skip:
        res["blender"] = blender_view(args.out, fps)
    json.dump(res, sys.stdout, indent=1)
    print()


if __name__ == "__main__":
    main()
