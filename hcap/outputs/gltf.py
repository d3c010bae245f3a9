"""``capture.glb``: the skinned body with its animation (and the face with its expressions), via pygltflib.

Layout of the file (glTF 2.0, binary):

* node 0 ``body``: the skinned body mesh (skin 0);
* nodes 1..J: the joints, named as the body's, parented as its skeleton; a joint's translation is
  its rest offset from its parent (the root's: its rest position plus the animated root
  translation) and its rotation the animated local rotation.  hcap's rest frames are axis aligned,
  so the inverse bind matrices are the translations ``T(-rest_joint)``;
* optionally node J+1 ``face``: the face model's mesh (the fitted identity) as a child of the head
  joint, placed by ``face_in_head``, with one morph target per named blendshape and their weights
  animated (glTF's ``weights`` channel);
* one animation, ``capture``: LINEAR samplers at the frame times.

glTF allows 4 joint influences per vertex set; the body's strongest 4 weights are kept and
renormalised (the error this costs is measured by the tests: a vertex with <= 4 influences is exact).
The frame is glTF's: Y up, metres, which is the body's model frame, so poses must be given in a
Y-up world frame (:func:`hcap.merge.world_poses`), not in depth-camera space.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
import torch

from hcap.so3 import axis_angle_to_quaternion, quaternion_to_matrix

MAX_INFLUENCES = 4


@dataclass
class FaceMorphs:
    """The face part of the file: neutral mesh, blendshape deltas and their weights over time."""

    vertices: np.ndarray      # (V, 3) neutral face of the fitted identity, face-model frame
    triangles: np.ndarray     # (T, 3)
    deltas: np.ndarray        # (E, V, 3) per blendshape at weight 1
    names: list[str]
    weights: np.ndarray       # (F, E) per frame, [0, 1]
    face_in_head: np.ndarray  # (4, 4) face-model frame -> the head joint's frame


def face_morphs(model, w_id: np.ndarray, weights: np.ndarray, face_in_head: np.ndarray) -> FaceMorphs:
    """Morph targets of a :class:`hcap.face.BilinearFaceModel` with named blendshapes for identity ``w_id``.

    The expression factor's rows are the training expressions (neutral, then each blendshape at
    weight 1), so blendshape e's delta is ``face(w_id, U[1 + e]) - face(w_id, U[0])``.
    """
    if model.expression_names is None or model.expression_factor is None:
        raise ValueError("the face model has no named blendshapes")
    U = model.expression_factor
    wid = torch.as_tensor(np.asarray(w_id, np.float32)).reshape(1, -1)
    with torch.no_grad():
        faces = model(wid.expand(U.shape[0], -1), U).double().numpy()  # (1 + E, V, 3)
    return FaceMorphs(faces[0], model.triangles.numpy(), faces[1:] - faces[0], list(model.expression_names),
                      np.clip(np.asarray(weights, np.float64), 0, 1), np.asarray(face_in_head, np.float64))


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
        import pygltflib as g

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


def write_glb(path: str | os.PathLike, body, q_world: np.ndarray, fps: float, face: FaceMorphs | None = None,
              head: str = "Head") -> None:
    """Write the animated, skinned body (and face) as a binary glTF, atomically.

    Args:
        body: the :class:`hcap.body.SkinnedBody`.
        q_world: (F, 3 + 3J) poses in a Y-up world frame (metres).
        fps: frame rate of the animation.
        face: optional :class:`FaceMorphs` (attached to joint ``head``).
    """
    import pygltflib as g

    from hcap.io.atomic import atomic_path

    q = np.asarray(q_world, dtype=np.float64)
    J = body.num_joints
    F = len(q)
    if q.ndim != 2 or q.shape[1] != body.pose_dim or F == 0:
        raise ValueError(f"q_world must be (F > 0, {body.pose_dim}), got {q.shape}")
    rest = body.rest_joints.double().numpy()
    parents = body.parents.numpy()
    gltf = g.GLTF2(asset=g.Asset(generator="hcap", version="2.0"))
    gltf.scene = 0
    buf = _Buffer(gltf)
    FLOAT, U16, U32 = g.FLOAT, g.UNSIGNED_SHORT, g.UNSIGNED_INT
    ARRAY, ELEMENT = g.ARRAY_BUFFER, g.ELEMENT_ARRAY_BUFFER

    # Mesh and skin.
    verts = body.rest_vertices.numpy().astype(np.float32)
    faces = body.faces.numpy().astype(np.uint32)
    jidx, jw = top_influences(body.skin_weights.numpy())
    attrs = g.Attributes(POSITION=buf.add(verts, FLOAT, g.VEC3, ARRAY, minmax=True),
                         JOINTS_0=buf.add(jidx, U16, g.VEC4, ARRAY), WEIGHTS_0=buf.add(jw, FLOAT, g.VEC4, ARRAY))
    prim = g.Primitive(attributes=attrs, indices=buf.add(faces.reshape(-1), U32, g.SCALAR, ELEMENT))
    gltf.meshes.append(g.Mesh(name="body", primitives=[prim]))
    ibm = np.tile(np.eye(4, dtype=np.float32), (J, 1, 1))
    ibm[:, :3, 3] = -rest
    # glTF matrices are column-major: write the transposes' rows.
    ibm_acc = buf.add(np.ascontiguousarray(np.transpose(ibm, (0, 2, 1))).reshape(J, 16), FLOAT, g.MAT4)

    # Nodes: 0 the mesh, 1..J the joints.
    offsets = rest.copy()
    offsets[1:] = rest[1:] - rest[parents[1:]]
    gltf.nodes.append(g.Node(name="body", mesh=0, skin=0))
    for j in range(J):
        gltf.nodes.append(g.Node(name=body.joint_names[j], translation=offsets[j].tolist(), rotation=[0.0, 0.0, 0.0, 1.0],
                                 children=[1 + c for c in range(J) if parents[c] == j]))
    gltf.skins.append(g.Skin(name="body", joints=list(range(1, J + 1)), skeleton=1, inverseBindMatrices=ibm_acc))
    scene_nodes = [0, 1]

    # Animation.
    times = (np.arange(F) / float(fps)).astype(np.float32)
    t_acc = buf.add(times, FLOAT, g.SCALAR, minmax=True)
    aa = q[:, 3:].reshape(F, J, 3)
    quats = _quat_xyzw(aa).astype(np.float32)  # (F, J, 4)
    samplers, channels = [], []
    for j in range(J):
        samplers.append(g.AnimationSampler(input=t_acc, output=buf.add(quats[:, j], FLOAT, g.VEC4), interpolation="LINEAR"))
        channels.append(g.AnimationChannel(sampler=len(samplers) - 1, target=g.AnimationChannelTarget(node=1 + j, path="rotation")))
    root_t = (rest[0] + q[:, :3]).astype(np.float32)
    gltf.nodes[1].translation = root_t[0].tolist()
    samplers.append(g.AnimationSampler(input=t_acc, output=buf.add(root_t, FLOAT, g.VEC3), interpolation="LINEAR"))
    channels.append(g.AnimationChannel(sampler=len(samplers) - 1, target=g.AnimationChannelTarget(node=1, path="translation")))

    if face is not None:
        fv = face.vertices.astype(np.float32)
        targets = [g.Attributes(POSITION=buf.add(d.astype(np.float32), FLOAT, g.VEC3, ARRAY, minmax=True)) for d in face.deltas]
        fprim = g.Primitive(attributes=g.Attributes(POSITION=buf.add(fv, FLOAT, g.VEC3, ARRAY, minmax=True)),
                            indices=buf.add(face.triangles.astype(np.uint32).reshape(-1), U32, g.SCALAR, ELEMENT),
                            targets=targets)
        gltf.meshes.append(g.Mesh(name="face", primitives=[fprim], weights=[0.0] * len(targets),
                                  extras={"targetNames": list(face.names)}))
        h = 1 + body.joint_index(head)
        M = face.face_in_head
        gltf.nodes.append(g.Node(name="face", mesh=1, matrix=M.T.reshape(-1).astype(float).tolist()))
        gltf.nodes[h].children = list(gltf.nodes[h].children or []) + [len(gltf.nodes) - 1]
        w = np.clip(face.weights, 0, 1).astype(np.float32).reshape(-1)  # (F * E,) frame-major, as glTF wants
        samplers.append(g.AnimationSampler(input=t_acc, output=buf.add(w, FLOAT, g.SCALAR), interpolation="LINEAR"))
        channels.append(g.AnimationChannel(sampler=len(samplers) - 1,
                                           target=g.AnimationChannelTarget(node=len(gltf.nodes) - 1, path="weights")))
    gltf.animations.append(g.Animation(name="capture", samplers=samplers, channels=channels))
    gltf.scenes.append(g.Scene(nodes=scene_nodes))
    gltf.buffers.append(g.Buffer(byteLength=len(buf.data)))
    gltf.set_binary_blob(bytes(buf.data))
    with atomic_path(path, suffix=".glb") as tmp:
        gltf.save_binary(str(tmp))


# -- reading back (for checks) -----------------------------------------------------------------
def _accessor(gltf, blob: bytes, index: int) -> np.ndarray:
    import pygltflib as g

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
    import pygltflib as g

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
