"""``capture.glb``: one skinned, animated avatar (the body with the fitted face's head), via pygltflib.

Layout of the file (glTF 2.0, binary; validated with 0 errors and 0 warnings by Khronos's glTF-Validator,
see ``benchmarks/check_clients.py``):

* node 0 ``avatar``: the skinned mesh (skin 0), one primitive: POSITION, NORMAL, JOINTS_0,
  WEIGHTS_0, one skin material, and (with a face) one morph target per named blendshape (sparse
  accessors: only the face's vertices move) whose weights are animated (``weights`` channel);
  :func:`hcap.outputs.avatar.build_avatar` makes it (the face's head replaces the body's);
* nodes 1..J: the joints, named as the body's, parented as its skeleton; a joint's translation is
  its rest offset from its parent (the root's: its rest position plus the animated root
  translation) and its rotation the animated local rotation.  hcap's rest frames are axis aligned,
  so the inverse bind matrices are the translations ``T(-rest_joint)``;
* one animation, ``capture``: LINEAR samplers keyed at exactly ``k / fps`` (k = 0..F-1);
* the scene's ``extras``: ``fps``, ``frames``, ``units`` ("metres"), ``up`` ("+Y").  glTF has no
  frame rate field; Blender's importer places keys at ``t * scene fps`` and imports scene extras as
  the scene's custom properties, so a scene set to ``scene["fps"]`` has a key on every frame.

glTF allows 4 joint influences per vertex set; the strongest 4 weights are kept and renormalised
(the error this costs is measured by the tests: a vertex with <= 4 influences is exact).  The frame
is glTF's: Y up, metres, which is the body's model frame, so poses must be given in a Y-up world
frame (:func:`hcap.merge.world_poses`), not in depth-camera space.
"""

from __future__ import annotations

import os

import numpy as np
import pygltflib as g

from hcap.io.atomic import atomic_path
from hcap.outputs.avatar import Avatar, FaceMorphs, build_avatar, vertex_normals
from hcap.so3 import axis_angle_to_quaternion, quaternion_to_matrix

MAX_INFLUENCES = 4
#: The avatar's material: a skin tone (linear RGB, glTF's baseColorFactor), not metallic, fairly rough.
SKIN_RGBA = (0.72, 0.46, 0.36, 1.0)
SKIN_ROUGHNESS = 0.65
#: Morph-target deltas below this (metres) are left out of the sparse accessors (0.01 mm).
SPARSE_EPS_M = 1e-5


def top_influences(weights: np.ndarray, k: int = MAX_INFLUENCES) -> tuple[np.ndarray, np.ndarray]:
    """Joint indices (V, k) uint16 and renormalised weights (V, k) float32 of each vertex's k strongest joints.

    Example:
        >>> j, w = top_influences(np.array([[0.1, 0.2, 0.3, 0.4, 0.0]]), 2)
        >>> j.tolist(), [round(float(x), 4) for x in w[0]]
        ([[3, 2]], [0.5714, 0.4286])
    """
    W = np.asarray(weights, dtype=np.float64)
    idx = np.argsort(-W, axis=1)[:, :k]
    w = np.take_along_axis(W, idx, axis=1)
    w = w / np.maximum(w.sum(1, keepdims=True), 1e-12)
    idx = np.where(w > 0, idx, 0)
    return idx.astype(np.uint16), w.astype(np.float32)


def _quat_xyzw(aa: np.ndarray) -> np.ndarray:
    q = axis_angle_to_quaternion(aa.reshape(-1, 3))  # x, y, z, w
    # Keep consecutive keys in one hemisphere so LINEAR interpolation takes the short way.
    q = q.reshape(aa.shape[:-1] + (4,))
    if q.ndim == 3:
        for f in range(1, q.shape[0]):
            flip = (q[f] * q[f - 1]).sum(-1) < 0
            q[f, flip] *= -1
    return q


class _Buffer:
    """Accumulates binary data, buffer views and accessors for a pygltflib document."""

    def __init__(self, gltf):
        self.gltf = gltf
        self.data = bytearray()

    def add(self, array: np.ndarray, component: int, kind: str, target: int | None = None,
            minmax: bool = False) -> int:
        arr = np.ascontiguousarray(array)
        while len(self.data) % 4:
            self.data.append(0)
        offset = len(self.data)
        self.data.extend(arr.tobytes())
        view = g.BufferView(buffer=0, byteOffset=offset, byteLength=arr.nbytes, target=target)
        self.gltf.bufferViews.append(view)
        count = arr.shape[0]
        acc = g.Accessor(bufferView=len(self.gltf.bufferViews) - 1, componentType=component, count=count, type=kind)
        if minmax:
            flat = arr.reshape(count, -1)
            acc.min = flat.min(0).astype(float).tolist()
            acc.max = flat.max(0).astype(float).tolist()
        self.gltf.accessors.append(acc)
        return len(self.gltf.accessors) - 1

    def add_sparse_vec3(self, deltas: np.ndarray, eps: float) -> int:
        """A VEC3 float accessor of ``deltas`` (V, 3) stored sparse: zeros but for rows above ``eps``."""
        rows = np.flatnonzero(np.abs(deltas).max(1) > eps).astype(np.uint32)
        if len(rows) == 0:
            rows = np.array([0], np.uint32)  # a sparse accessor needs at least one entry
        vals = np.ascontiguousarray(deltas[rows], dtype=np.float32)
        full = np.zeros_like(deltas, dtype=np.float32)
        full[rows] = vals

        def view(arr):
            while len(self.data) % 4:
                self.data.append(0)
            off = len(self.data)
            self.data.extend(arr.tobytes())
            self.gltf.bufferViews.append(g.BufferView(buffer=0, byteOffset=off, byteLength=arr.nbytes))
            return len(self.gltf.bufferViews) - 1

        sparse = g.Sparse(count=len(rows), indices=g.AccessorSparseIndices(bufferView=view(rows), componentType=g.UNSIGNED_INT),
                          values=g.AccessorSparseValues(bufferView=view(vals)))
        acc = g.Accessor(componentType=g.FLOAT, count=len(deltas), type=g.VEC3, sparse=sparse, byteOffset=None,
                         min=full.min(0).astype(float).tolist(), max=full.max(0).astype(float).tolist())
        self.gltf.accessors.append(acc)
        return len(self.gltf.accessors) - 1


def _mesh_and_skin(body, face: FaceMorphs | None):
    """(vertices, triangles, normals, skin weights, face_start, deltas, names) of the avatar; the body
    alone (with its normals) when there is no face."""
    if face is None:
        V = body.rest_vertices.double().numpy()
        T = body.faces.numpy().astype(np.int64)
        return V, T, vertex_normals(V, T), body.skin_weights.double().numpy(), len(V), None, []
    av: Avatar = build_avatar(body, face)
    return av.vertices, av.triangles, av.normals, av.skin_weights, av.face_start, av.deltas, av.names


def write_glb(path: str | os.PathLike, body, q_world: np.ndarray, fps: float, face: FaceMorphs | None = None) -> None:
    """Write the animated, skinned avatar (the body, with the face's head when ``face`` is given), atomically.

    Args:
        body: the :class:`hcap.body.SkinnedBody`.
        q_world: (F, 3 + 3J) poses in a Y-up world frame (metres), the floor at y = 0.
        fps: frame rate of the take (keys at k / fps; the scene's ``extras["fps"]``).
        face: optional :class:`FaceMorphs` (its mesh replaces the body's head, its weights animate).
    """
    q = np.asarray(q_world, dtype=np.float64)
    J = body.num_joints
    F = len(q)
    if q.ndim != 2 or q.shape[1] != body.pose_dim or F == 0:
        raise ValueError(f"q_world must be (F > 0, {body.pose_dim}), got {q.shape}")
    if not fps > 0:
        raise ValueError(f"fps must be positive, got {fps}")
    rest = body.rest_joints.double().numpy()
    parents = body.parents.numpy()
    gltf = g.GLTF2(asset=g.Asset(generator="hcap", version="2.0"))
    gltf.scene = 0
    buf = _Buffer(gltf)
    FLOAT, U16, U32 = g.FLOAT, g.UNSIGNED_SHORT, g.UNSIGNED_INT
    ARRAY, ELEMENT = g.ARRAY_BUFFER, g.ELEMENT_ARRAY_BUFFER

    # Mesh, material and skin.
    V, T, N, W, face_start, deltas, names = _mesh_and_skin(body, face)
    jidx, jw = top_influences(W)
    attrs = g.Attributes(POSITION=buf.add(V.astype(np.float32), FLOAT, g.VEC3, ARRAY, minmax=True),
                         NORMAL=buf.add(N.astype(np.float32), FLOAT, g.VEC3, ARRAY),
                         JOINTS_0=buf.add(jidx, U16, g.VEC4, ARRAY), WEIGHTS_0=buf.add(jw, FLOAT, g.VEC4, ARRAY))
    gltf.materials.append(g.Material(name="skin", pbrMetallicRoughness=g.PbrMetallicRoughness(
        baseColorFactor=list(SKIN_RGBA), metallicFactor=0.0, roughnessFactor=SKIN_ROUGHNESS)))
    prim = g.Primitive(attributes=attrs, indices=buf.add(T.astype(np.uint32).reshape(-1), U32, g.SCALAR, ELEMENT),
                       material=0)
    mesh = g.Mesh(name="avatar", primitives=[prim])
    if deltas is not None:
        full = np.zeros((len(V), 3))
        targets = []
        for d in deltas:
            full[face_start:] = d
            targets.append(g.Attributes(POSITION=buf.add_sparse_vec3(full, SPARSE_EPS_M)))
        prim.targets = targets
        mesh.weights = [0.0] * len(targets)
        mesh.extras = {"targetNames": list(names)}
    gltf.meshes.append(mesh)
    ibm = np.tile(np.eye(4, dtype=np.float32), (J, 1, 1))
    ibm[:, :3, 3] = -rest
    # glTF matrices are column-major: write the transposes' rows.
    ibm_acc = buf.add(np.ascontiguousarray(np.transpose(ibm, (0, 2, 1))).reshape(J, 16), FLOAT, g.MAT4)

    # Nodes: 0 the mesh, 1..J the joints.
    offsets = rest.copy()
    offsets[1:] = rest[1:] - rest[parents[1:]]
    gltf.nodes.append(g.Node(name="avatar", mesh=0, skin=0))
    for j in range(J):
        gltf.nodes.append(g.Node(name=body.joint_names[j], translation=offsets[j].tolist(), rotation=[0.0, 0.0, 0.0, 1.0],
                                 children=[1 + c for c in range(J) if parents[c] == j]))
    gltf.skins.append(g.Skin(name="body", joints=list(range(1, J + 1)), skeleton=1, inverseBindMatrices=ibm_acc))

    # Animation, keyed at k / fps.
    times = (np.arange(F) / float(fps)).astype(np.float32)
    t_acc = buf.add(times, FLOAT, g.SCALAR, minmax=True)
    aa = q[:, 3:].reshape(F, J, 3)
    quats = _quat_xyzw(aa).astype(np.float32)  # (F, J, 4)
    quats /= np.linalg.norm(quats, axis=-1, keepdims=True)
    samplers, channels = [], []
    for j in range(J):
        samplers.append(g.AnimationSampler(input=t_acc, output=buf.add(quats[:, j], FLOAT, g.VEC4), interpolation="LINEAR"))
        channels.append(g.AnimationChannel(sampler=len(samplers) - 1, target=g.AnimationChannelTarget(node=1 + j, path="rotation")))
    root_t = (rest[0] + q[:, :3]).astype(np.float32)
    # The nodes' own TRS are the first frame's pose (what a client shows without playing the animation).
    gltf.nodes[1].translation = root_t[0].astype(float).tolist()
    for j in range(J):
        gltf.nodes[1 + j].rotation = quats[0, j].astype(float).tolist()
    samplers.append(g.AnimationSampler(input=t_acc, output=buf.add(root_t, FLOAT, g.VEC3), interpolation="LINEAR"))
    channels.append(g.AnimationChannel(sampler=len(samplers) - 1, target=g.AnimationChannelTarget(node=1, path="translation")))
    if deltas is not None:
        w = np.clip(face.weights, 0, 1).astype(np.float32).reshape(-1)  # (F * E,) frame-major, as glTF wants
        samplers.append(g.AnimationSampler(input=t_acc, output=buf.add(w, FLOAT, g.SCALAR), interpolation="LINEAR"))
        channels.append(g.AnimationChannel(sampler=len(samplers) - 1, target=g.AnimationChannelTarget(node=0, path="weights")))
    gltf.animations.append(g.Animation(name="capture", samplers=samplers, channels=channels))
    gltf.scenes.append(g.Scene(name="capture", nodes=[0, 1],
                               extras={"fps": float(fps), "frames": int(F), "units": "metres", "up": "+Y"}))
    gltf.buffers.append(g.Buffer(byteLength=len(buf.data)))
    gltf.set_binary_blob(bytes(buf.data))
    with atomic_path(path, suffix=".glb") as tmp:
        gltf.save_binary(str(tmp))


# -- reading back (for checks) -----------------------------------------------------------------
def _accessor(gltf, blob: bytes, index: int) -> np.ndarray:
    acc = gltf.accessors[index]
    view = gltf.bufferViews[acc.bufferView]
    dtype = {g.FLOAT: np.float32, g.UNSIGNED_SHORT: np.uint16, g.UNSIGNED_INT: np.uint32, g.UNSIGNED_BYTE: np.uint8}[acc.componentType]
    width = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}[acc.type]
    start = (view.byteOffset or 0) + (acc.byteOffset or 0)
    arr = np.frombuffer(blob, dtype=dtype, count=acc.count * width, offset=start)
    return arr.reshape(acc.count, width) if width > 1 else arr


def posed_vertices_from_glb(path: str | os.PathLike, frame: int) -> np.ndarray:
    """Skin the body mesh of a glb written by :func:`write_glb` at key ``frame``, by glTF's rules
    (node TRS from the animation, joint matrix = global(joint) · inverseBind, v' = Σ w_i J_i v)."""
    gltf = g.GLTF2().load(str(path))
    blob = gltf.binary_blob()
    nodes = gltf.nodes
    T = [np.array(n.translation or [0, 0, 0], dtype=np.float64) for n in nodes]
    R = [np.array(n.rotation or [0, 0, 0, 1], dtype=np.float64) for n in nodes]
    anim = gltf.animations[0]
    for ch in anim.channels:
        s = anim.samplers[ch.sampler]
        out = _accessor(gltf, blob, s.output)
        if ch.target.path == "rotation":
            R[ch.target.node] = out[frame].astype(np.float64)
        elif ch.target.path == "translation":
            T[ch.target.node] = out[frame].astype(np.float64)
    local = []
    for i, n in enumerate(nodes):
        M = np.eye(4)
        if n.matrix:
            M = np.array(n.matrix, dtype=np.float64).reshape(4, 4).T
        else:
            M[:3, :3] = quaternion_to_matrix(R[i])
            M[:3, 3] = T[i]
        local.append(M)
    parent = {c: i for i, n in enumerate(nodes) for c in (n.children or [])}
    glob: dict[int, np.ndarray] = {}

    def world(i):
        if i not in glob:
            glob[i] = (world(parent[i]) @ local[i]) if i in parent else local[i]
        return glob[i]

    skin = gltf.skins[0]
    ibm = _accessor(gltf, blob, skin.inverseBindMatrices).reshape(-1, 4, 4).transpose(0, 2, 1).astype(np.float64)
    joint_m = np.stack([world(n) @ ibm[k] for k, n in enumerate(skin.joints)])
    prim = gltf.meshes[nodes[0].mesh].primitives[0]
    V = _accessor(gltf, blob, prim.attributes.POSITION).astype(np.float64)
    Jn = _accessor(gltf, blob, prim.attributes.JOINTS_0).astype(np.int64)
    W = _accessor(gltf, blob, prim.attributes.WEIGHTS_0).astype(np.float64)
    Vh = np.c_[V, np.ones(len(V))]
    out = np.zeros((len(V), 3))
    for k in range(Jn.shape[1]):
        out += W[:, k:k + 1] * np.einsum("vij,vj->vi", joint_m[Jn[:, k]], Vh)[:, :3]
    return out
