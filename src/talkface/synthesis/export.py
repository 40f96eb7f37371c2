"""Exports for other tools: markers as C3D and CSV, the animated mesh as glTF 2.0 binary.

CSV layout (one header row, comma-separated, '.' decimal point, no index column)::

    frame,time,UL_X,UL_Y,UL_Z,LL_X,...      frame 0-based; time = frame / rate in seconds;
    0,0.000000,0.0000,-0.5000,64.6000,...   positions in mm (head frame: X to the talker's
                                            left, Y up, Z anterior); a missing value is empty

glTF (``.glb``): one mesh whose base is the neutral face (positions, normals, uint32 indices)
with K morph targets, the principal components of the vertex motion (uncentred, so all weights
0 is the neutral face), and one animation whose LINEAR sampler drives the K weights at
``sample_rate`` Hz. K is the smallest number of components that explains ``variance`` of the
motion's energy, at most ``max_targets``; weights are scaled into [-1, 1]. Each target also
carries a NORMAL delta (the normals of neutral + target minus the neutral normals), a
first-order approximation that keeps the shading moving in three.js and Blender. Target names
(``pc00``...) are in ``mesh.extras.targetNames``, which Blender's importer uses for shape keys.

Blendshape exports (the 52 ARKit weights of a blendshape face, plain arrays in):

- ``write_arkit_csv``: the Live Link Face CSV layout (Epic's iOS app, read by Unreal's
  LiveLinkFaceImporter, Blender / Maya / MotionBuilder Live Link Face importers)::

      Timecode,BlendShapeCount,EyeBlinkLeft,...,TongueOut,HeadYaw,HeadPitch,HeadRoll,
          LeftEyeYaw,LeftEyePitch,LeftEyeRoll,RightEyeYaw,RightEyePitch,RightEyeRoll
      00:00:00:00.000,61,0.00000000,...

  ``Timecode`` is ``HH:MM:SS:FF.sss`` (FF the frame within the second at the CSV's rate, sss
  the sub-frame in thousandths: 000, the rows fall on frames), ``BlendShapeCount`` 61 (the 52
  shapes and the 9 rotations), the weights in [0, 1], the head and eye rotations 0 (the face
  is in the head frame and the eyes are not synthesised). The rate is 60 fps unless asked;
  the 120 Hz weights are resampled by a polyphase anti-aliasing filter
  (:func:`resample_weights`), not picked every other frame.
- ``write_blendshape_glb``: the base mesh with one morph target per blendshape, named in
  ``mesh.extras.targetNames`` (three.js ``morphTargetDictionary``, Blender shape keys, VRM /
  avatar tools retarget by these names), and the weights animated (LINEAR).

Public API
----------
write_markers_c3d    (T, M, 3) mm -> C3D (labelled, 120 Hz by default)
write_markers_csv    (T, M, 3) mm -> CSV as above
pca_morph_targets    (T, V, 3) -> targets (K, V, 3), weights (T, K), explained fraction
write_glb            (T, V, 3) + faces -> .glb with morph targets and a weights animation
resample_weights     (T, K) at one rate -> (N, K) at another, anti-aliased
write_arkit_csv      52 names + weights (T, 52) -> Live Link Face CSV
write_blendshape_glb mesh + deltas (K, V, 3) + weights (T, K) -> .glb with named targets
LIVE_LINK_FACE_COLUMNS  the CSV's header, in its order
is_talkface_glb, is_talkface_markers_csv, is_talkface_arkit_csv
                     True for a file these writers wrote (the check before an output is
                     replaced: ``talkface.io.check_outputs``)

How talkface recognises its own exports (an existing output is replaced only if it is one):

- glb: ``asset.generator`` is ``talkface <version>`` and ``asset.extras.talkface_sha256`` the
  SHA-256 of the file with those 64 digits read as zeros (``talkface.io.sign_file``): a glb
  another tool re-exported writes its own generator, and one edited with the asset copied
  along fails the digest.
- CSV has no place for a mark every reader tolerates (the Live Link Face header is fixed and
  its importers take every line after it as a frame; the markers CSV is read by pandas,
  spreadsheets and numpy.loadtxt with one header row). A CSV is talkface's when it is, line
  for line, what the writer writes: the exact header (the Live Link Face columns in the
  writer's order; ``frame,time`` and ``<label>_X,_Y,_Z`` triples), LF line ends and a final
  one, and every row in the writer's number format: frames 0, 1, 2, ... and their times on
  one rate (6 decimals), positions with 4 decimals or empty; time codes ``HH:MM:SS:FF.sss``
  increasing, the count 61, 52 weights in [0, 1] with 8 decimals and 9 rotations written as
  ``0.00000000``. A capture of the Live Link Face app has head and eye rotations, a
  spreadsheet's save changes the number format or line ends, a hand-written file its
  decimals: none of them matches.
"""

from __future__ import annotations

import json
import logging
import math
import re
import struct
from fractions import Fraction
from pathlib import Path

import numpy as np

from talkface.corpus.formats import write_c3d
from talkface.errors import ParameterError
from talkface.io import DIGEST_BLANK, GENERATOR, atomic_output, file_sha256, is_generator, sign_file
from talkface.signal import FRAME_RATE
from talkface.synthesis.mesh import vertex_normals

log = logging.getLogger(__name__)

DEFAULT_VARIANCE = 0.999
MAX_TARGETS = 32
#: keyframes decomposed at once by the glb's PCA (more are projected, see ``_key_pca``)
PCA_MAX_KEYS = 4000
PCA_BLOCK = 256
ARKIT_CSV_RATE = 60.0

# The Live Link Face CSV header in the order the app writes it. Source: the header row as
# reproduced by Live Link Face CSV readers, e.g. the Blender reader built on JimWest's
# PyLiveLinkFace (``LIVE_LINK_FACE_HEADER``) and a LiveLinkFace-to-MetaHuman exporter's test
# ("byte-for-byte from a real LiveLinkFace capture's own header row"; that capture spells the
# second column "BlendshapeCount", the readers "BlendShapeCount", which this file writes).
# The order is not Apple's ARFaceAnchor.BlendShapeLocation listing: JawRight comes before
# JawLeft and MouthRight before MouthLeft.
_LLF_SHAPES = (
    "EyeBlinkLeft EyeLookDownLeft EyeLookInLeft EyeLookOutLeft EyeLookUpLeft EyeSquintLeft "
    "EyeWideLeft EyeBlinkRight EyeLookDownRight EyeLookInRight EyeLookOutRight EyeLookUpRight "
    "EyeSquintRight EyeWideRight JawForward JawRight JawLeft JawOpen MouthClose MouthFunnel "
    "MouthPucker MouthRight MouthLeft MouthSmileLeft MouthSmileRight MouthFrownLeft "
    "MouthFrownRight MouthDimpleLeft MouthDimpleRight MouthStretchLeft MouthStretchRight "
    "MouthRollLower MouthRollUpper MouthShrugLower MouthShrugUpper MouthPressLeft "
    "MouthPressRight MouthLowerDownLeft MouthLowerDownRight MouthUpperUpLeft MouthUpperUpRight "
    "BrowDownLeft BrowDownRight BrowInnerUp BrowOuterUpLeft BrowOuterUpRight CheekPuff "
    "CheekSquintLeft CheekSquintRight NoseSneerLeft NoseSneerRight TongueOut").split()
_LLF_ROTATIONS = ("HeadYaw HeadPitch HeadRoll LeftEyeYaw LeftEyePitch LeftEyeRoll RightEyeYaw "
                  "RightEyePitch RightEyeRoll").split()
#: the CSV's columns: Timecode, BlendShapeCount, the 52 shapes, the 9 rotations
LIVE_LINK_FACE_COLUMNS = ("Timecode", "BlendShapeCount", *_LLF_SHAPES, *_LLF_ROTATIONS)


def _check_markers(points: np.ndarray, labels) -> np.ndarray:
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 3 or points.shape[2] != 3 or points.shape[1] != len(labels):
        raise ParameterError(f"points: expected shape (T, {len(labels)}, 3), got {points.shape}")
    if len(set(labels)) != len(labels):
        raise ParameterError(f"labels: duplicates in {list(labels)}")
    return points


def write_markers_c3d(path: str | Path, points: np.ndarray, labels: list[str], *,
                      rate: float = FRAME_RATE) -> Path:
    """Markers (T, M, 3) in mm to a labelled C3D file (written atomically)."""
    points = _check_markers(points, labels)
    return write_c3d(path, points, list(labels), rate)


def write_markers_csv(path: str | Path, points: np.ndarray, labels: list[str], *,
                      rate: float = FRAME_RATE) -> Path:
    """Markers (T, M, 3) in mm to CSV: ``frame,time,<label>_X,<label>_Y,<label>_Z,...``."""
    points = _check_markers(points, labels)
    t, m, _ = points.shape
    header = ["frame", "time"] + [f"{lb}_{ax}" for lb in labels for ax in "XYZ"]
    flat = points.reshape(t, 3 * m)
    path = Path(path)
    with atomic_output(path, suffix=".csv") as tmp, open(tmp, "w", newline="") as fh:
        fh.write(",".join(header) + "\n")
        for i in range(t):
            vals = ("" if not np.isfinite(v) else f"{v:.4f}" for v in flat[i])
            fh.write(f"{i},{i / rate:.6f}," + ",".join(vals) + "\n")
    return path


def pca_morph_targets(
    vertices: np.ndarray,
    neutral: np.ndarray,
    *,
    variance: float = DEFAULT_VARIANCE,
    max_targets: int = MAX_TARGETS,
) -> tuple[np.ndarray, np.ndarray, float]:
    """Principal components of the vertex motion as morph targets.

    (T, V, 3), (V, 3) -> (K, V, 3), (T, K).

    The displacement D = vertices - neutral, flattened to (T, 3V), is approximated by
    ``weights @ targets``: the leading K terms of its SVD (uncentred), with each weight column
    scaled to a maximum magnitude of 1.

    Returns
    -------
    targets : ndarray of shape (K, V, 3)
    weights : ndarray of shape (T, K)
    explained : float
        Fraction of sum(D^2) the K targets reproduce (1.0 when there is no motion).
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    neutral = np.asarray(neutral, dtype=np.float64)
    if vertices.ndim != 3 or vertices.shape[1:] != neutral.shape or neutral.shape[-1:] != (3,):
        raise ParameterError(f"vertices, neutral: expected (T, V, 3) and (V, 3), got "
                             f"{vertices.shape}, {neutral.shape}")
    if not 0 < variance <= 1:
        raise ParameterError(f"variance: expected a fraction in (0, 1], got {variance}")
    if max_targets < 1:
        raise ParameterError(f"max_targets: expected >= 1, got {max_targets}")
    t, v, _ = vertices.shape
    d = (vertices - neutral).reshape(t, 3 * v)
    # SVD through the small Gram matrix: LAPACK's SVD of a (T, 3V) matrix took seconds here,
    # the (T, T) eigenproblem milliseconds; the discarded tail is where precision is lost
    energy, u = np.linalg.eigh(d @ d.T)
    energy, u = np.maximum(energy[::-1], 0.0), u[:, ::-1]
    total = energy.sum()
    if total <= 0:
        return np.zeros((1, v, 3)), np.zeros((t, 1)), 1.0
    cum = np.cumsum(energy) / total
    k = min(int(np.searchsorted(cum, variance - 1e-12) + 1), max_targets, t)
    k = max(1, min(k, int((energy > total * 1e-15).sum())))
    s = np.sqrt(energy[:k])
    vt = (u[:, :k].T @ d) / s[:, None]
    w = u[:, :k] * s
    peak = np.abs(w).max(axis=0)
    peak = np.where(peak > 0, peak, 1.0)
    return (vt[:k] * peak[:, None]).reshape(k, v, 3), w / peak, float(cum[k - 1])


def _key_pca(keys_at, n_keys: int, neutral: np.ndarray, variance: float,
             max_targets: int) -> tuple[np.ndarray, np.ndarray, float]:
    """:func:`pca_morph_targets` of ``n_keys`` keyframes fetched by ``keys_at(index)``.

    Up to ``PCA_MAX_KEYS`` keyframes are decomposed at once. Beyond that (over two minutes of
    speech at 30 Hz) the components come from that many keyframes spread evenly over the
    animation, and every keyframe's weights are its projection onto them, computed in blocks:
    memory stays bounded and ``explained`` is measured on all keyframes.
    """
    if n_keys <= PCA_MAX_KEYS:
        return pca_morph_targets(keys_at(np.arange(n_keys)), neutral, variance=variance,
                                 max_targets=max_targets)
    sub = np.unique(np.linspace(0, n_keys - 1, PCA_MAX_KEYS).round().astype(int))
    targets, _, _ = pca_morph_targets(keys_at(sub), neutral, variance=variance,
                                      max_targets=max_targets)
    flat = targets.reshape(len(targets), -1)
    norm = np.linalg.norm(flat, axis=1)
    basis = flat / np.where(norm > 0, norm, 1.0)[:, None]  # orthonormal rows
    weights = np.empty((n_keys, len(targets)))
    total = 0.0
    for start in range(0, n_keys, PCA_BLOCK):
        sel = np.arange(start, min(start + PCA_BLOCK, n_keys))
        d = (keys_at(sel) - neutral).reshape(len(sel), -1)
        weights[sel] = d @ basis.T
        total += float((d**2).sum())
    explained = float((weights**2).sum() / total) if total > 0 else 1.0
    peak = np.abs(weights).max(axis=0)
    peak = np.where(peak > 0, peak, 1.0)
    return (basis * peak[:, None]).reshape(targets.shape), weights / peak, explained


def glb_key_frames(n_frames: int, rate: float = FRAME_RATE,
                   sample_rate: float = 30.0) -> tuple[np.ndarray, np.ndarray]:
    """The frames and times of a glb animation's keys: every 1/sample_rate s, plus the last
    frame when the trajectory ends between two keys. Returns ``(index (N,), times (N,))``;
    ``index`` is the nearest frame of each key (exact when ``rate / sample_rate`` is whole)."""
    if sample_rate <= 0 or rate <= 0:
        raise ParameterError(f"rate, sample_rate: expected > 0, got {rate}, {sample_rate}")
    last = (n_frames - 1) / rate
    n_out = max(1, math.floor(last * sample_rate + 1e-9) + 1)
    times = np.arange(n_out) / sample_rate
    if last - times[-1] > 1e-9:  # the trajectory ends between two samples: one key at its end
        times = np.append(times, last)
    return np.minimum(np.round(times * rate).astype(int), n_frames - 1), times


def write_glb(
    path: str | Path,
    vertices: np.ndarray,
    faces: np.ndarray,
    *,
    neutral: np.ndarray | None = None,
    rate: float = FRAME_RATE,
    sample_rate: float = 30.0,
    variance: float = DEFAULT_VARIANCE,
    max_targets: int = MAX_TARGETS,
    colours: np.ndarray | None = None,
    times: np.ndarray | None = None,
) -> dict:
    """Write the mesh animation as glTF 2.0 binary with PCA morph targets.

    Each principal component is stored as two morph targets, ``pcNN+`` (the component) and
    ``pcNN-`` (its negative), driven by the positive and the negative part of its weight, so
    that every weight lies in [0, 1]: Blender clamps shape keys to [0, 1] by default, and its
    glTF importer widens the range from the first keyframe only (KhronosGroup/glTF-Blender-IO
    #1364), so signed weights played wrong there by up to 17 mm. The split is exact under the
    LINEAR interpolation the animation uses (w = w+ - w- at every key, and both interpolate
    linearly). The animation's last key is at the trajectory's last frame.

    Parameters
    ----------
    path : str or Path
        The ``.glb`` file (written atomically).
    vertices : ndarray of shape (T, V, 3), or a lazy source of frames
        Animated mesh at ``rate`` Hz, mm (a lazy source: see
        :func:`talkface.synthesis.render.frame_source`; only the keyframes are fetched). glTF's
        unit is the metre: positions are written in metres so the face has its real size in
        Blender and three.js.
    faces : ndarray of shape (F, 3)
    neutral : ndarray of shape (V, 3), optional
        The base mesh; defaults to the first frame.
    rate : float
        Rate of ``vertices``.
    sample_rate : float
        Rate of the weights animation (30 Hz; pass ``rate`` to keep every frame).
    variance, max_targets
        See :func:`pca_morph_targets`.
    times : ndarray of shape (T,), optional
        The key times (s, increasing) of ``vertices``, which are then the keyframes as they
        are (``rate`` and ``sample_rate`` unused): e.g. the mesh deformed only at
        :func:`glb_key_frames`.
    colours : ndarray of shape (V, 3), optional
        Linear RGB in [0, 1] per vertex (``COLOR_0``; e.g. the face model's parts from
        :func:`talkface.synthesis.render.vertex_colours`); the material is then white so the
        colours show as they are. Default: one skin colour.

    Returns
    -------
    dict
        ``{"components": K, "targets": 2K, "explained": fraction, "times": (N,) seconds,
        "weights": (N, 2K)}`` (the stored weights, all in [0, 1]).
    """
    from talkface.synthesis.render import frame_source

    vertices = frame_source(vertices, "vertices")
    faces = np.asarray(faces)
    n_frames = len(vertices)
    neutral = (vertices[np.array([0])][0] if neutral is None
               else np.asarray(neutral, dtype=np.float64))
    if times is None:
        _, times = glb_key_frames(n_frames, rate, sample_rate)
        # the trajectory linearly interpolated at the key times (frames of it when the
        # rates divide, as 120 and 30 Hz do)
        pos = times * rate
        lo = np.minimum(np.floor(pos + 1e-9).astype(int), n_frames - 1)
        hi = np.minimum(lo + 1, n_frames - 1)
        frac = np.clip(pos - lo, 0.0, 1.0)

        def keys_at(sel: np.ndarray) -> np.ndarray:
            a = np.asarray(vertices[lo[sel]], dtype=np.float64)
            if not frac[sel].any():
                return a
            f = frac[sel][:, None, None]
            return a * (1 - f) + np.asarray(vertices[hi[sel]], dtype=np.float64) * f
    else:
        times = np.asarray(times, dtype=np.float64)
        if times.shape != (n_frames,) or np.any(np.diff(times) <= 0):
            raise ParameterError(f"times: expected {n_frames} increasing times, got "
                                 f"shape {times.shape}")

        def keys_at(sel: np.ndarray) -> np.ndarray:
            return np.asarray(vertices[sel], dtype=np.float64)
    # the PCA is taken over the keyframes: what the file stores is what it explains
    targets, w_pc, explained = _key_pca(keys_at, len(times), neutral, variance, max_targets)
    n_pc = len(targets)
    # (pc00+, pc00-, pc01+, ...): targets and the positive / negative parts of the weights
    targets = np.stack([targets, -targets], axis=1).reshape((2 * n_pc,) + targets.shape[1:])
    w_out = np.stack([np.maximum(w_pc, 0.0), np.maximum(-w_pc, 0.0)], axis=2).reshape(
        len(times), 2 * n_pc)
    k = 2 * n_pc
    names = [f"pc{j // 2:02d}{'+-'[j % 2]}" for j in range(k)]
    _save_morph_glb(path, neutral, faces, targets, names, times, w_out, colours)
    log.info("wrote %s: %d morph targets (%d components, %.4f of the motion), %d weight "
             "samples", path, k, n_pc, explained, len(times))
    return {"components": n_pc, "targets": k, "explained": explained, "times": times,
            "weights": w_out}


def _save_morph_glb(path: str | Path, neutral: np.ndarray, faces: np.ndarray,
                    targets: np.ndarray, names: list[str], times: np.ndarray,
                    weights: np.ndarray, colours: np.ndarray | None) -> None:
    """One mesh with morph targets and their weights animation as glTF 2.0 binary.

    (V, 3) mm, (F, 3), targets (K, V, 3) mm, K names (``mesh.extras.targetNames``), key times
    (N,) s, weights (N, K) under a LINEAR sampler, optional colours (V, 3) linear RGB. Written
    in metres (glTF's unit), atomically; NORMAL deltas as in :func:`write_glb`.
    """
    import pygltflib as g

    k = len(targets)
    if colours is not None:
        colours = np.asarray(colours, dtype=np.float64)
        if colours.shape != neutral.shape:
            raise ParameterError(f"colours: expected shape {neutral.shape}, got {colours.shape}")
    mm = 1e-3
    base_n = vertex_normals(neutral, faces)
    target_n = vertex_normals(neutral[None] + targets, faces) - base_n

    blob = bytearray()
    views: list = []
    accessors: list = []

    def add(arr: np.ndarray, gl_type: str, comp: int, target: int | None,
            minmax: bool = False) -> int:
        data = np.ascontiguousarray(arr).tobytes()
        while len(blob) % 4:
            blob.append(0)
        views.append(g.BufferView(buffer=0, byteOffset=len(blob), byteLength=len(data),
                                  target=target))
        blob.extend(data)
        acc = g.Accessor(bufferView=len(views) - 1, componentType=comp,
                         count=int(arr.shape[0]), type=gl_type)
        if minmax:
            a2 = arr.reshape(arr.shape[0], -1)
            acc.min = [float(x) for x in a2.min(0)]
            acc.max = [float(x) for x in a2.max(0)]
        accessors.append(acc)
        return len(accessors) - 1

    f32 = np.float32
    pos = add((neutral * mm).astype(f32), g.VEC3, g.FLOAT, g.ARRAY_BUFFER, minmax=True)
    nrm = add(base_n.astype(f32), g.VEC3, g.FLOAT, g.ARRAY_BUFFER)
    idx = add(faces.astype(np.uint32).ravel(), g.SCALAR, g.UNSIGNED_INT,
              g.ELEMENT_ARRAY_BUFFER, minmax=True)
    morph = []
    for j in range(k):
        tp = add((targets[j] * mm).astype(f32), g.VEC3, g.FLOAT, g.ARRAY_BUFFER, minmax=True)
        tn = add(target_n[j].astype(f32), g.VEC3, g.FLOAT, g.ARRAY_BUFFER)
        morph.append({"POSITION": tp, "NORMAL": tn})
    t_acc = add(times.astype(f32), g.SCALAR, g.FLOAT, None, minmax=True)
    w_acc = add(np.asarray(weights).astype(f32).ravel(), g.SCALAR, g.FLOAT, None)

    attrs = g.Attributes(POSITION=pos, NORMAL=nrm)
    if colours is not None:
        attrs.COLOR_0 = add(np.clip(colours, 0, 1).astype(f32), g.VEC3, g.FLOAT, g.ARRAY_BUFFER)
    prim = g.Primitive(attributes=attrs, indices=idx, targets=morph, material=0)
    base_colour = [1.0, 1.0, 1.0, 1.0] if colours is not None else [0.86, 0.67, 0.56, 1.0]
    doc = g.GLTF2(
        asset=g.Asset(version="2.0", generator=GENERATOR,
                      extras={_GLB_DIGEST: DIGEST_BLANK}),
        scene=0,
        scenes=[g.Scene(nodes=[0])],
        nodes=[g.Node(mesh=0, name="face")],
        meshes=[g.Mesh(primitives=[prim], weights=[0.0] * k, name="face",
                       extras={"targetNames": names})],
        materials=[g.Material(name="skin", pbrMetallicRoughness=g.PbrMetallicRoughness(
            baseColorFactor=base_colour, metallicFactor=0.0,
            roughnessFactor=0.6), doubleSided=True)],
        animations=[g.Animation(name="speech", samplers=[g.AnimationSampler(
            input=t_acc, output=w_acc, interpolation="LINEAR")], channels=[g.AnimationChannel(
                sampler=0, target=g.AnimationChannelTarget(node=0, path="weights"))])],
        accessors=accessors,
        bufferViews=views,
        buffers=[g.Buffer(byteLength=len(blob))],
    )
    doc.set_binary_blob(bytes(blob))
    path = Path(path)
    with atomic_output(path, suffix=".glb") as tmp:
        doc.save_binary(str(tmp))
        at = _glb_digest_offset(tmp, DIGEST_BLANK)
        if at is None:
            raise ParameterError(f"{path}: the glb's digest is not where talkface expects it")
        sign_file(tmp, at)


#: the member of ``asset.extras`` holding a talkface glb's SHA-256
_GLB_DIGEST = "talkface_sha256"


def _glb_json(path: Path) -> tuple[int, bytes] | None:
    """A glb's JSON chunk and its file offset (None when the file is not a glTF 2 binary)."""
    with open(path, "rb") as fh:
        head = fh.read(20)
        if len(head) < 20:
            return None
        magic, version, _, length, kind = struct.unpack("<4sIII4s", head)
        if magic != b"glTF" or version != 2 or kind != b"JSON" or length > 64 << 20:
            return None
        text = fh.read(length)
    return (20, text) if len(text) == length else None


def _glb_digest_offset(path: Path, digest: str) -> int | None:
    """The file offset of ``digest`` in the glb's JSON chunk, where it occurs once."""
    found = _glb_json(path)
    if found is None:
        return None
    start, text = found
    needle = f'"{_GLB_DIGEST}": "{digest}"'.encode()
    at = text.find(needle)
    if at < 0 or text.find(needle, at + 1) >= 0:
        needle = f'"{_GLB_DIGEST}":"{digest}"'.encode()
        at = text.find(needle)
        if at < 0 or text.find(needle, at + 1) >= 0:
            return None
    return start + at + len(needle) - 65


def is_talkface_glb(path: str | Path) -> bool:
    """True if ``path`` is a glb these writers wrote and nothing changed since (module
    docstring)."""
    path = Path(path)
    found = _glb_json(path)
    if found is None:
        return False
    try:
        asset = json.loads(found[1].decode("utf-8")).get("asset", {})
    except (ValueError, UnicodeDecodeError, AttributeError):
        return False
    extras = asset.get("extras") if isinstance(asset, dict) else None
    digest = extras.get(_GLB_DIGEST) if isinstance(extras, dict) else None
    if not (is_generator(asset.get("generator")) and isinstance(digest, str)
            and re.fullmatch(r"[0-9a-f]{64}", digest) and digest != DIGEST_BLANK):
        return False
    at = _glb_digest_offset(path, digest)
    return at is not None and file_sha256(path, blank=at) == digest


def resample_weights(weights: np.ndarray, rate: float, out_rate: float) -> tuple[np.ndarray,
                                                                                np.ndarray]:
    """Blendshape weights at another rate: (T, K) at ``rate`` -> times (N,), (N, K).

    A polyphase FIR resampler (``scipy.signal.resample_poly``, Kaiser-windowed low-pass at the
    lower of the two Nyquist rates, the ends extended by a fitted line so they do not droop)
    evaluated at ``n / out_rate`` for every n with ``n / out_rate <= (T - 1) / rate``; the
    result is clipped to [0, 1] against the filter's small ripple. Picking every other frame
    would fold motion above the new Nyquist rate back into the speech band. The ratio is
    ``out_rate / rate`` as a fraction with a denominator of at most 1000.
    """
    import scipy.signal

    w = np.asarray(weights, dtype=np.float64)
    if w.ndim != 2 or len(w) == 0:
        raise ParameterError(f"weights: expected shape (T >= 1, K), got {w.shape}")
    if not (rate > 0 and out_rate > 0):
        raise ParameterError(f"rate, out_rate: expected > 0, got {rate}, {out_rate}")
    if not np.isfinite(w).all():
        raise ParameterError("weights: expected finite values")
    n_out = math.floor((len(w) - 1) / rate * out_rate + 1e-9) + 1
    times = np.arange(n_out) / out_rate
    ratio = Fraction(out_rate / rate).limit_denominator(1000)
    if ratio == 1:
        return times, np.clip(w[:n_out], 0.0, 1.0)
    if len(w) < 2:
        return times, np.clip(np.repeat(w[:1], n_out, axis=0), 0.0, 1.0)
    out = scipy.signal.resample_poly(w, ratio.numerator, ratio.denominator, axis=0,
                                     padtype="line")
    if len(out) < n_out:  # the last sample by the fraction's rounding: hold the end
        out = np.vstack([out, np.repeat(out[-1:], n_out - len(out), axis=0)])
    return times, np.clip(out[:n_out], 0.0, 1.0)


def _timecode(seconds: float, fps: float) -> str:
    """``HH:MM:SS:FF.sss``: FF the frame within the second, sss the sub-frame in thousandths."""
    sec = math.floor(seconds + 1e-9)
    frames = max(0.0, (seconds - sec) * fps)
    ff = math.floor(frames + 1e-6)
    sub = min(max(frames - ff, 0.0), 0.999)
    hh, rem = divmod(sec, 3600)
    mm, ss = divmod(rem, 60)
    return f"{hh:02d}:{mm:02d}:{ss:02d}:{ff:02d}.{int(sub * 1000):03d}"


def _check_blendshapes(names, weights) -> tuple[list[str], np.ndarray]:
    names = [str(n) for n in names]
    weights = np.asarray(weights, dtype=np.float64)
    if weights.ndim != 2 or weights.shape[1] != len(names):
        raise ParameterError(f"weights: expected shape (T, {len(names)}), got {weights.shape}")
    if len(set(names)) != len(names):
        raise ParameterError(f"names: duplicates in {names}")
    return names, weights


def write_arkit_csv(path: str | Path, names, weights: np.ndarray, *, rate: float = FRAME_RATE,
                    out_rate: float = ARKIT_CSV_RATE) -> Path:
    """The 52 ARKit weights as a Live Link Face CSV (layout in the module docstring).

    Parameters
    ----------
    path : str or Path
        The ``.csv`` (written atomically).
    names : sequence of 52 str
        ARKit blendshape names in any order, ``jawOpen`` or ``JawOpen`` (first letter's case
        is free); the columns follow :data:`LIVE_LINK_FACE_COLUMNS` whatever the order here.
    weights : ndarray of shape (T, 52)
        In [0, 1] at ``rate`` Hz.
    out_rate : float
        Rows per second (Live Link Face records at 60).
    """
    names, weights = _check_blendshapes(names, weights)
    pascal = [n[:1].upper() + n[1:] for n in names]
    unknown = sorted(set(pascal) - set(_LLF_SHAPES))
    missing = [n for n in _LLF_SHAPES if n not in pascal]
    if unknown or missing:
        raise ParameterError("names: the 52 ARKit blendshapes are needed"
                             + (f"; unknown: {', '.join(unknown)}" if unknown else "")
                             + (f"; missing: {', '.join(missing)}" if missing else ""))
    times, w = resample_weights(weights, rate, out_rate)
    w = w[:, [pascal.index(n) for n in _LLF_SHAPES]]
    rot = ",".join(["0.00000000"] * len(_LLF_ROTATIONS))
    count = len(_LLF_SHAPES) + len(_LLF_ROTATIONS)
    path = Path(path)
    with atomic_output(path, suffix=".csv") as tmp, open(tmp, "w", newline="") as fh:
        fh.write(",".join(LIVE_LINK_FACE_COLUMNS) + "\n")
        for t, row in zip(times, w, strict=True):
            fh.write(f"{_timecode(t, out_rate)},{count},"
                     + ",".join(f"{v:.8f}" for v in row) + f",{rot}\n")
    log.info("wrote %s: %d rows at %g fps", path, len(times), out_rate)
    return path


def _csv_lines(path: Path) -> list[str] | None:
    """The lines of a CSV as the writers write it (ASCII, LF ends, a final one), else None."""
    try:
        raw = path.read_bytes()
    except OSError:
        return None
    if not raw.endswith(b"\n") or b"\r" in raw or not raw.isascii():
        return None
    return raw.decode("ascii")[:-1].split("\n")


_MM = re.compile(r"-?\d+\.\d{4}")
_SECONDS = re.compile(r"\d+\.\d{6}")


def is_talkface_markers_csv(path: str | Path) -> bool:
    """True if ``path`` is, line for line, a CSV :func:`write_markers_csv` writes (module
    docstring)."""
    lines = _csv_lines(Path(path))
    if not lines:
        return False
    header = lines[0].split(",")
    axes = header[2:]
    labels = [a[:-2] for a in axes[::3]]
    if (header[:2] != ["frame", "time"] or not axes or len(axes) % 3
            or axes != [f"{lb}_{ax}" for lb in labels for ax in "XYZ"]
            or len(set(labels)) != len(labels)):
        return False
    rows = [line.split(",") for line in lines[1:]]
    times = []
    for i, row in enumerate(rows):
        if (len(row) != len(header) or row[0] != str(i) or not _SECONDS.fullmatch(row[1])
                or not all(v == "" or _MM.fullmatch(v) for v in row[2:])):
            return False
        times.append(float(row[1]))
    if len(times) > 1:  # one rate: time = frame / rate, to the 6 decimals written
        step = times[-1] / (len(times) - 1)
        if step <= 0 or any(abs(t - i * step) > 1.5e-6 for i, t in enumerate(times)):
            return False
    return not times or times[0] == 0.0


_TIMECODE = re.compile(r"(\d{2}):(\d{2}):(\d{2}):(\d{2})\.(\d{3})")
_WEIGHT = re.compile(r"(0\.\d{8}|1\.00000000)")


def is_talkface_arkit_csv(path: str | Path) -> bool:
    """True if ``path`` is, line for line, a Live Link Face CSV :func:`write_arkit_csv`
    writes (module docstring)."""
    lines = _csv_lines(Path(path))
    if not lines or lines[0] != ",".join(LIVE_LINK_FACE_COLUMNS) or len(lines) < 2:
        return False
    count, n_shapes = str(len(_LLF_SHAPES) + len(_LLF_ROTATIONS)), len(_LLF_SHAPES)
    zero = ["0.00000000"] * len(_LLF_ROTATIONS)
    last: tuple[int, ...] = ()
    for line in lines[1:]:
        row = line.split(",")
        code = _TIMECODE.fullmatch(row[0])
        if (code is None or len(row) != len(LIVE_LINK_FACE_COLUMNS) or row[1] != count
                or not all(_WEIGHT.fullmatch(v) for v in row[2:2 + n_shapes])
                or row[2 + n_shapes:] != zero):
            return False
        stamp = tuple(int(x) for x in code.groups())
        if stamp <= last:
            return False
        last = stamp
    return True


def write_blendshape_glb(
    path: str | Path,
    vertices: np.ndarray,
    faces: np.ndarray,
    deltas: np.ndarray,
    weights: np.ndarray,
    names,
    *,
    rate: float = FRAME_RATE,
    sample_rate: float | None = 60.0,
    colours: np.ndarray | None = None,
) -> dict:
    """A blendshape face as glTF 2.0 binary: one named morph target per blendshape.

    Parameters
    ----------
    path : str or Path
        The ``.glb`` (written atomically).
    vertices : ndarray of shape (V, 3)
        The rest mesh, mm.
    faces : ndarray of shape (F, 3)
    deltas : ndarray of shape (K, V, 3)
        Each blendshape's vertex offsets at weight 1, mm.
    weights : ndarray of shape (T, K)
        In [0, 1] at ``rate`` Hz.
    names : sequence of K str
        The targets' names (``mesh.extras.targetNames``), e.g. the ARKit names.
    sample_rate : float or None
        Rate of the weights animation, resampled by :func:`resample_weights`; None keeps the
        frames as they are.
    colours : ndarray of shape (V, 3), optional
        As in :func:`write_glb`.

    Returns
    -------
    dict
        ``{"targets": K, "times": (N,), "weights": (N, K)}`` as stored.
    """
    names, weights = _check_blendshapes(names, weights)
    vertices = np.asarray(vertices, dtype=np.float64)
    deltas = np.asarray(deltas, dtype=np.float64)
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise ParameterError(f"vertices: expected shape (V, 3), got {vertices.shape}")
    if deltas.shape != (len(names),) + vertices.shape:
        raise ParameterError(f"deltas: expected shape ({len(names)}, {len(vertices)}, 3), got "
                             f"{deltas.shape}")
    if len(weights) == 0 or not np.isfinite(weights).all():
        raise ParameterError("weights: expected at least one frame of finite values")
    if colours is not None and np.shape(colours) != vertices.shape:
        raise ParameterError(f"colours: expected shape {vertices.shape}, got "
                             f"{np.shape(colours)}")
    if sample_rate is None:
        times, w = np.arange(len(weights)) / rate, weights
    else:
        times, w = resample_weights(weights, rate, sample_rate)
        last = (len(weights) - 1) / rate
        if last - times[-1] > 1e-9:  # the trajectory ends between two keys: one at its end
            times, w = np.append(times, last), np.vstack([w, np.clip(weights[-1:], 0, 1)])
    if len(times) == 1:  # glTF animations need two keys to have a duration
        times, w = np.array([0.0, 1.0 / (sample_rate or rate)]), np.vstack([w, w])
    _save_morph_glb(path, vertices, np.asarray(faces), deltas, names, times, w,
                    None if colours is None else np.asarray(colours, dtype=np.float64))
    log.info("wrote %s: %d named morph targets, %d weight samples", path, len(names),
             len(times))
    return {"targets": len(names), "times": times, "weights": w}
