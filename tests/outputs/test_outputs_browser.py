"""The outputs in headless Chromium (slow; needs the ``chromium`` package): the offline 3D view draws
and turns the avatar, and the overlay videos (VP8 WebM) play."""

from __future__ import annotations

import os
import shutil
import subprocess
import tempfile

import numpy as np
import pytest

pytestmark = pytest.mark.slow

FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
         "--no-first-run"]


def _chromium():
    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    if exe is None:
        if os.environ.get("CI") == "true":
            pytest.fail("chromium is not installed (apt-get install chromium)")
        pytest.skip("chromium is not installed (apt-get install chromium)")
    return exe


def _run(args, timeout=240):
    with tempfile.TemporaryDirectory() as profile:
        return subprocess.run([_chromium(), *FLAGS, f"--user-data-dir={profile}", *args], capture_output=True, text=True,
                              timeout=timeout)


def _skin_fraction(png) -> float:
    import cv2

    img = cv2.imread(str(png)).astype(int)
    b, g, r = img[..., 0], img[..., 1], img[..., 2]
    # the skin material lit: red above green above blue, clearly coloured (the background is grey)
    return float(((r > g + 15) & (g > b + 5) & (r > 120)).mean())


def test_the_3d_view_draws_and_turns_the_avatar_offline(tmp_path):
    import cv2

    from hcap.body.model import SkinnedBody
    from hcap.face.model import BilinearFaceModel
    from hcap.outputs import face_morphs, write_glb
    from hcap.outputs.viewer import viewer_page

    body = SkinnedBody.load("default")
    model = BilinearFaceModel.load("default")
    F = 30
    q = np.zeros((F, body.pose_dim))
    q[:, 3 + 3 * body.joint_index("LeftArm") + 2] = np.linspace(0, 1.2, F)   # an arm coming up
    fih = np.eye(4)
    fih[:3, :3] = np.diag([1.0, -1.0, -1.0])
    fih[:3, 3] = [-0.005, 0.015, 0.06]
    face = face_morphs(model, model.id_mean.numpy(), np.zeros((F, len(model.expression_names))), fih)
    write_glb(tmp_path / "capture.glb", body, q, 30.0, face)
    page = tmp_path / "view.html"
    page.write_text(viewer_page((tmp_path / "capture.glb").read_bytes()))
    shots = []
    for budget in (1500, 6000):
        png = tmp_path / f"shot_{budget}.png"
        _run(["--window-size=800,640", f"--virtual-time-budget={budget}", f"--screenshot={png}", page.as_uri()])
        assert png.is_file(), "chromium wrote no screenshot"
        shots.append(png)
    fractions = [_skin_fraction(p) for p in shots]
    assert min(fractions) > 0.01, fractions           # the avatar is drawn, in its skin colour
    a, b = (cv2.imread(str(p)).astype(int) for p in shots)
    assert np.abs(a - b).mean() > 0.5                 # and it turns (and moves) between the two
    # Nothing fetched: the page has no URL but its data: modules.
    assert "http://" not in page.read_text() and "https://" not in page.read_text().split("</script>")[-1]


def test_overlay_videos_play_in_chromium(tmp_path):
    import html
    import json

    from hcap.io.video import AtomicVideoWriter

    F, fps, size = 45, 30.0, (160, 120)
    vid = AtomicVideoWriter(tmp_path / "face_overlay.webm", fps, size, 90)
    for k in range(F):
        img = np.zeros((size[1], size[0], 3), np.uint8)
        img[:, : 3 * k + 1] = (40, 120, 220)
        vid.write(img)
    vid.close()
    page = tmp_path / "v.html"
    page.write_text("<!doctype html><html><body><pre id=out>waiting</pre><video id=v muted src='face_overlay.webm'>"
                    "</video><script>const v=document.getElementById('v');"
                    "v.onloadedmetadata=()=>{document.getElementById('out').textContent='RESULT'+JSON.stringify("
                    "{w:v.videoWidth,h:v.videoHeight,d:v.duration})};"
                    "v.onerror=()=>{document.getElementById('out').textContent='RESULT'+JSON.stringify("
                    "{error:v.error&&v.error.code})};</script></body></html>")
    p = _run(["--virtual-time-budget=5000", "--allow-file-access-from-files", "--dump-dom", page.as_uri()])
    assert "RESULT" in p.stdout, p.stderr[-400:]
    res = json.loads(html.unescape(p.stdout.split("RESULT", 1)[1].split("</pre>", 1)[0]))
    assert res.get("w") == size[0] and res.get("h") == size[1], res
    assert abs(res["d"] - F / fps) < 0.1, res
