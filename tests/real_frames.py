"""Loaders for the real depth frames of ``../shared/data`` (depth/ and real/), with their intrinsics
as the data READMEs give them.  Tests reach them through the ``shared_data`` fixture."""

from __future__ import annotations

import json

import cv2
import numpy as np

from hcap.camera import Camera


def kinect(fx: float = 525.0, cx: float = 319.5, cy: float = 239.5) -> Camera:
    return Camera(np.array([[fx, 0, cx], [0, fx, cy], [0, 0, 1.0]]), size=(640, 480))


def five_people(shared_data):
    """The PCL five-people frame: raw depth (mm), registered colour, camera."""
    folder = shared_data("depth/kinect_v1_five_people")
    raw = cv2.imread(str(folder / "five_people_depth_mm.png"), cv2.IMREAD_UNCHANGED)
    rgb = cv2.imread(str(folder / "five_people_rgb.png"), cv2.IMREAD_COLOR)
    return raw, rgb, kinect()


# The five people's image columns (x0, x1) in the five-people frame, left to right (by inspection
# of the registered colour image); each walks away from the camera.
FIVE_PEOPLE_COLUMNS = ((0, 150), (140, 250), (270, 370), (370, 470), (460, 640))


def one_of_five(raw: np.ndarray, k: int) -> np.ndarray:
    """The five-people depth with everything outside person ``k``'s columns blanked."""
    x0, x1 = FIVE_PEOPLE_COLUMNS[k]
    out = np.zeros_like(raw)
    out[:, x0:x1] = raw[:, x0:x1]
    return out


def realsense(shared_data):
    """The two D415 frames (0: the person, 1: holding a board) and the camera (640x360, half of 1280x720)."""
    folder = shared_data("depth/realsense_d415_person")
    devices = json.loads((folder / "device_repository.json").read_text())
    dev = next(d for d in devices if d["Device"] == "M11")
    k = next(v for e in dev["Depth Intrinsics"] for key, v in e.items() if key == "1280x720")
    cam = Camera(np.array(k).reshape(3, 3), size=(1280, 720)).scaled((640, 360))
    raws = [cv2.imread(str(folder / f"0_M11_depth_{i}.png"), cv2.IMREAD_UNCHANGED) for i in (0, 1)]
    return raws, cam


def skeltrack(shared_data):
    """The 12 Kinect v1 arm-pose snapshots (raw mm) and the nominal camera."""
    files = sorted(shared_data("real/skeltrack_kinect_v1_arms/frames").glob("depth-data-*"))
    return [np.fromfile(f, "<u2").reshape(480, 640) for f in files], kinect(585.0, 320.0, 240.0)


def turntable_files(shared_data):
    return sorted(shared_data("real/person_turntable_kinect/frames").glob("*_depth.png"))


def turntable_camera() -> Camera:
    return kinect(525.0, 320.0, 240.0)


def turntable_reference_yaw_deg(depth_file) -> float:
    """The reference rotation of a turntable frame (its ``_camera.xml``) as a yaw about the vertical, degrees."""
    fs = cv2.FileStorage(str(depth_file).replace("_depth.png", "_camera.xml"), cv2.FILE_STORAGE_READ)
    R = fs.getNode("R").mat()
    fs.release()
    return float(np.degrees(np.arctan2(R[0, 2], R[2, 2])))


def objects(shared_data):
    files = sorted(shared_data("depth/kinect_v1_objects").glob("*_depth.tiff"))
    return [cv2.imread(str(f), cv2.IMREAD_UNCHANGED) for f in files], kinect(525.0, 320.0, 240.0)


def torso_yaw_deg(joints: np.ndarray, joint_names, up=(0.0, -1.0, 0.0)) -> np.ndarray:
    """(F,) yaw of the tracked torso about ``up`` (camera space), degrees: 0 facing the camera,
    +-180 its back to it.  The torso's left-right axis is the mean of the shoulders' and the hips'
    (LeftArm - RightArm, LeftUpLeg - RightUpLeg); forward is that axis crossed with up."""
    names = list(map(str, joint_names))
    J = np.asarray(joints, dtype=np.float64)
    lat = (J[:, names.index("LeftArm")] - J[:, names.index("RightArm")]
           + J[:, names.index("LeftUpLeg")] - J[:, names.index("RightUpLeg")])
    u = np.asarray(up, dtype=np.float64) / np.linalg.norm(up)
    fwd = np.cross(lat, u)
    fwd -= (fwd @ u)[:, None] * u
    toward = np.array([0.0, 0.0, -1.0]) - (np.array([0.0, 0.0, -1.0]) @ u) * u
    side = np.cross(u, toward)
    return np.degrees(np.arctan2(fwd @ side, fwd @ toward))


def wrap_deg(a):
    return (np.asarray(a, dtype=np.float64) + 180.0) % 360.0 - 180.0
