"""A 3D view of ``capture.glb`` inside an HTML page that works offline, opened straight from disk.

three.js (r160, MIT, shipped in ``hcap/assets/viewer/`` by ``scripts/build_viewer.py`` from its npm
release) and the glb are embedded in the page: the modules as ``data:`` URLs in an import map, the
glb as base64 (a page opened from ``file://`` may fetch neither a module nor a file by URL in
Chromium).  The view plays the take's animation at its rate and turns slowly round the avatar; drag
to orbit.  ``window.hcapViewer`` reports ``{ready, frames, error}`` for tests and headless checks.
"""

from __future__ import annotations

import base64
import html
import json
from pathlib import Path

ASSET_DIR = Path(__file__).resolve().parent.parent / "assets" / "viewer"
MODULES = {"three": "three.module.min.js", "three/addons/utils/BufferGeometryUtils.js": "BufferGeometryUtils.js",
           "three/addons/loaders/GLTFLoader.js": "GLTFLoader.js",
           "three/addons/controls/OrbitControls.js": "OrbitControls.js"}

_SCRIPT = """
import * as THREE from 'three';
import { GLTFLoader } from 'three/addons/loaders/GLTFLoader.js';
import { OrbitControls } from 'three/addons/controls/OrbitControls.js';
const state = window.hcapViewer = {ready: false, frames: 0, error: null};
try {
  const box = document.getElementById('%(id)s');
  const w = box.clientWidth || 640, h = %(height)d;
  const renderer = new THREE.WebGLRenderer({antialias: true, preserveDrawingBuffer: true});
  renderer.setSize(w, h);
  renderer.outputColorSpace = THREE.SRGBColorSpace;
  box.appendChild(renderer.domElement);
  const scene = new THREE.Scene();
  scene.background = new THREE.Color(0xf2f2f2);
  scene.add(new THREE.HemisphereLight(0xffffff, 0x8d7c6e, 2.2));
  const sun = new THREE.DirectionalLight(0xffffff, 2.0); sun.position.set(2, 4, 3); scene.add(sun);
  const grid = new THREE.GridHelper(4, 8, 0x888888, 0xcccccc); scene.add(grid);
  const camera = new THREE.PerspectiveCamera(35, w / h, 0.05, 50);
  camera.position.set(0, 1.1, 4.2);
  const controls = new OrbitControls(camera, renderer.domElement);
  controls.target.set(0, 0.9, 0); controls.autoRotate = true; controls.autoRotateSpeed = 4.0; controls.update();
  const bytes = Uint8Array.from(atob(document.getElementById('%(id)s-glb').textContent.trim()), c => c.charCodeAt(0));
  new GLTFLoader().parse(bytes.buffer, '', (gltf) => {
    scene.add(gltf.scene);
    const mixer = new THREE.AnimationMixer(gltf.scene);
    gltf.animations.forEach((clip) => mixer.clipAction(clip).play());
    const clock = new THREE.Clock();
    state.fps = (gltf.scene.userData || {}).fps || null;
    state.ready = true;
    renderer.setAnimationLoop(() => {
      mixer.update(Math.min(clock.getDelta(), 0.1));
      controls.update();
      renderer.render(scene, camera);
      state.frames += 1;
    });
  }, (err) => { state.error = String(err && err.message || err); });
} catch (err) { state.error = String(err && err.message || err); }
"""


def import_map() -> str:
    """The ``<script type="importmap">`` of the shipped three.js modules as ``data:`` URLs (put it in the
    page's head, before any module script)."""
    imports = {}
    for name, file in MODULES.items():
        data = base64.b64encode((ASSET_DIR / file).read_bytes()).decode("ascii")
        imports[name] = f"data:text/javascript;base64,{data}"
    return f'<script type="importmap">{json.dumps({"imports": imports})}</script>'


def viewer_block(glb: bytes, element_id: str = "hcap-3d", height: int = 480) -> str:
    """The view's ``<div>``, the embedded glb and its module script (needs :func:`import_map` in the head)."""
    b64 = base64.b64encode(glb).decode("ascii")
    return (f'<div id="{html.escape(element_id)}" style="width:100%;height:{height}px;border:1px solid #ccc;box-sizing:border-box"></div>'
            f'<script type="application/octet-stream" id="{html.escape(element_id)}-glb">{b64}</script>'
            f'<script type="module">{_SCRIPT % {"id": element_id, "height": height}}</script>')


def viewer_page(glb: bytes, title: str = "capture.glb", height: int = 600) -> str:
    """A whole page with only the 3D view (what the headless-browser checks load)."""
    return (f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>{import_map()}"
            f"</head><body style='margin:0'>{viewer_block(glb, height=height)}</body></html>\n")
