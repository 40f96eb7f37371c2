"""Blendshape exports: the Live Link Face CSV and the glb with ARKit-named morph targets."""

from __future__ import annotations

import csv

import numpy as np
import pygltflib
import pytest

from talkface.errors import ParameterError
from talkface.synthesis.export import (
    resample_weights,
    write_arkit_csv,
    write_blendshape_glb,
)

# Apple's 52 ARKit blendshapes (ARFaceAnchor.BlendShapeLocation), as Apple lists them
ARKIT_52 = """eyeBlinkLeft eyeLookDownLeft eyeLookInLeft eyeLookOutLeft eyeLookUpLeft eyeSquintLeft
eyeWideLeft eyeBlinkRight eyeLookDownRight eyeLookInRight eyeLookOutRight eyeLookUpRight
eyeSquintRight eyeWideRight jawForward jawLeft jawRight jawOpen mouthClose mouthFunnel
mouthPucker mouthLeft mouthRight mouthSmileLeft mouthSmileRight mouthFrownLeft mouthFrownRight
mouthDimpleLeft mouthDimpleRight mouthStretchLeft mouthStretchRight mouthRollLower
mouthRollUpper mouthShrugLower mouthShrugUpper mouthPressLeft mouthPressRight
mouthLowerDownLeft mouthLowerDownRight mouthUpperUpLeft mouthUpperUpRight browDownLeft
browDownRight browInnerUp browOuterUpLeft browOuterUpRight cheekPuff cheekSquintLeft
cheekSquintRight noseSneerLeft noseSneerRight tongueOut""".split()
# the header row a Live Link Face capture starts with (typed here from the capture's layout,
# independently of the writer's table)
LIVE_LINK_HEADER = (
    "Timecode,BlendShapeCount,EyeBlinkLeft,EyeLookDownLeft,EyeLookInLeft,EyeLookOutLeft,"
    "EyeLookUpLeft,EyeSquintLeft,EyeWideLeft,EyeBlinkRight,EyeLookDownRight,EyeLookInRight,"
    "EyeLookOutRight,EyeLookUpRight,EyeSquintRight,EyeWideRight,JawForward,JawRight,JawLeft,"
    "JawOpen,MouthClose,MouthFunnel,MouthPucker,MouthRight,MouthLeft,MouthSmileLeft,"
    "MouthSmileRight,MouthFrownLeft,MouthFrownRight,MouthDimpleLeft,MouthDimpleRight,"
    "MouthStretchLeft,MouthStretchRight,MouthRollLower,MouthRollUpper,MouthShrugLower,"
    "MouthShrugUpper,MouthPressLeft,MouthPressRight,MouthLowerDownLeft,MouthLowerDownRight,"
    "MouthUpperUpLeft,MouthUpperUpRight,BrowDownLeft,BrowDownRight,BrowInnerUp,BrowOuterUpLeft,"
    "BrowOuterUpRight,CheekPuff,CheekSquintLeft,CheekSquintRight,NoseSneerLeft,NoseSneerRight,"
    "TongueOut,HeadYaw,HeadPitch,HeadRoll,LeftEyeYaw,LeftEyePitch,LeftEyeRoll,RightEyeYaw,"
    "RightEyePitch,RightEyeRoll").split(",")


def _smooth_weights(rng, t: int, k: int = 52) -> np.ndarray:
    """(T, K) weights in [0, 1] moving at speech rates (a few Hz) at 120 Hz."""
    time = np.arange(t) / 120.0
    f = rng.uniform(0.5, 6.0, k)
    ph = rng.uniform(0, 2 * np.pi, k)
    return 0.5 + 0.4 * np.sin(2 * np.pi * f * time[:, None] + ph)


def _read_csv(path):
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    return rows[0], rows[1:]


def test_live_link_csv_header_rows_and_values(tmp_path, rng):
    w = _smooth_weights(rng, 331)  # 2.75 s at 120 Hz
    order = rng.permutation(52)  # the writer must put every name in its column
    names = [ARKIT_52[i] for i in order]
    path = write_arkit_csv(tmp_path / "a.csv", names, w[:, order])
    header, rows = _read_csv(path)
    # the header: ARKit's 52 names (capitalised as Live Link Face writes them), in the order a
    # Live Link Face capture has them, then the 9 rotations
    assert header == LIVE_LINK_HEADER
    assert len(header) == 63
    assert sorted(h[0].lower() + h[1:] for h in header[2:54]) == sorted(ARKIT_52)
    assert len(rows) == 166  # 0 .. 2.75 s at 60 fps
    assert all(len(r) == 63 and r[1] == "61" for r in rows)
    # timecodes: HH:MM:SS:FF.sss, one frame of 60 per row
    tc = [r[0] for r in rows]
    assert tc[0] == "00:00:00:00.000" and tc[59] == "00:00:00:59.000"
    assert tc[60] == "00:00:01:00.000" and tc[-1] == "00:00:02:45.000"
    frames = [int(c[6:8]) * 60 + int(c[9:11]) for c in tc]
    assert frames == list(range(166))
    # values: each column is its weight at the row's time (these move slowly: 120 Hz sample
    # 2n is the 60 Hz row n to the filter's accuracy)
    got = np.array([[float(x) for x in r[2:54]] for r in rows])
    want = w[::2, [ARKIT_52.index(h[0].lower() + h[1:]) for h in header[2:54]]]
    assert np.abs(got - want)[3:-3].max() < 2e-3
    assert np.abs(got - want).max() < 2e-2
    assert (got >= 0).all() and (got <= 1).all()
    rot = np.array([[float(x) for x in r[54:]] for r in rows])
    assert not rot.any()


def test_resampling_keeps_speech_motion_and_removes_what_would_alias():
    t = np.arange(600) / 120.0
    slow = 0.5 + 0.3 * np.sin(2 * np.pi * 4.0 * t)
    fast = 0.1 * np.sin(2 * np.pi * 45.0 * t)  # above 60 fps's Nyquist rate (30 Hz)
    times, out = resample_weights((slow + fast)[:, None], 120.0, 60.0)
    np.testing.assert_allclose(times, np.arange(300) / 60.0)
    ref = 0.5 + 0.3 * np.sin(2 * np.pi * 4.0 * times)
    err = np.abs(out[:, 0] - ref)
    assert err[5:-5].max() < 0.01  # the 45 Hz part is gone, the 4 Hz part kept
    # every other frame, as a plain decimation would take, keeps the 45 Hz part folded to 15 Hz
    assert np.abs((slow + fast)[::2] - ref).max() > 0.09
    # a ratio that is not whole (120 -> 50 fps) and upsampling (120 -> 240 fps)
    for rate in (50.0, 240.0):
        times, out = resample_weights(slow[:, None], 120.0, rate)
        assert times[-1] <= t[-1] + 1e-12 and t[-1] - times[-1] < 1 / rate
        ref = 0.5 + 0.3 * np.sin(2 * np.pi * 4.0 * times)
        assert np.abs(out[:, 0] - ref)[5:-5].max() < 5e-3


def test_csv_errors(tmp_path, rng):
    w = _smooth_weights(rng, 20)
    with pytest.raises(ParameterError, match="missing: TongueOut"):
        write_arkit_csv(tmp_path / "a.csv", ARKIT_52[:51], w[:, :51])
    with pytest.raises(ParameterError, match="unknown: JawOpn"):
        write_arkit_csv(tmp_path / "a.csv", ARKIT_52[:51] + ["jawOpn"], w)
    with pytest.raises(ParameterError, match="expected shape"):
        write_arkit_csv(tmp_path / "a.csv", ARKIT_52, w[:, :50])
    assert not (tmp_path / "a.csv").exists()


def _read_glb_morph(path):
    """Everything a player needs, read with pygltflib: names, base, targets, times, weights."""
    doc = pygltflib.GLTF2().load(str(path))
    blob = doc.binary_blob()

    def arr(i):
        acc = doc.accessors[i]
        view = doc.bufferViews[acc.bufferView]
        n = {"SCALAR": 1, "VEC3": 3}[acc.type]
        dtype = {pygltflib.FLOAT: np.float32, pygltflib.UNSIGNED_INT: np.uint32}[
            acc.componentType]
        a = np.frombuffer(blob, dtype=dtype, count=acc.count * n,
                          offset=view.byteOffset + (acc.byteOffset or 0))
        return a.reshape(acc.count, n) if n > 1 else a

    mesh = doc.meshes[0]
    prim = mesh.primitives[0]
    base = arr(prim.attributes.POSITION)
    targets = np.stack([arr(t["POSITION"]) for t in prim.targets])
    sampler = doc.animations[0].samplers[0]
    times = arr(sampler.input)
    weights = arr(sampler.output).reshape(len(times), len(targets))
    assert doc.animations[0].channels[0].target.path == "weights"
    assert sampler.interpolation == "LINEAR"
    return mesh.extras["targetNames"], base, targets, times, weights, arr(prim.indices)


def test_blendshape_glb_reads_back_with_pygltflib(tmp_path, rng):
    v = rng.normal(0, 50, (40, 3))
    faces = np.array([rng.choice(40, 3, replace=False) for _ in range(30)])
    deltas = rng.normal(0, 2, (52, 40, 3))
    w = _smooth_weights(rng, 125)  # 1.0333 s at 120 Hz: ends between two 60 Hz keys
    info = write_blendshape_glb(tmp_path / "f.glb", v, faces, deltas, w, ARKIT_52)
    names, base, targets, times, weights, idx = _read_glb_morph(tmp_path / "f.glb")
    assert names == ARKIT_52
    np.testing.assert_allclose(base, v * 1e-3, rtol=1e-6, atol=1e-9)  # metres
    np.testing.assert_allclose(targets, deltas * 1e-3, rtol=1e-6, atol=1e-9)
    np.testing.assert_array_equal(idx.reshape(-1, 3), faces)
    assert times[0] == 0 and times[-1] == pytest.approx(124 / 120, abs=1e-6)
    np.testing.assert_allclose(times[:-1], np.arange(62) / 60.0, atol=1e-6)
    np.testing.assert_allclose(weights, info["weights"], atol=1e-6)
    # the face a player shows at the keys: base + sum_k w_k target_k, against the 120 Hz frame
    shown = base[None] + np.einsum("nk,kvd->nvd", weights, targets)
    frames = np.round(times * 120).astype(int)
    truth = (v[None] + np.einsum("nk,kvd->nvd", w[frames], deltas)) * 1e-3
    assert np.abs(shown - truth)[2:-2].max() < 5e-5  # metres: 0.05 mm
    with pytest.raises(ParameterError, match="deltas: expected shape"):
        write_blendshape_glb(tmp_path / "g.glb", v, faces, deltas[:, :10], w, ARKIT_52)
    assert not (tmp_path / "g.glb").exists()
