"""Exports: C3D and CSV markers, glTF binary with PCA morph targets."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from talkface.errors import ParameterError
from talkface.synthesis.export import (
    pca_morph_targets,
    write_glb,
    write_markers_c3d,
    write_markers_csv,
)
from talkface.synthesis.mesh import load_face_mesh

LABELS = ["UL", "LL", "LCL", "LCR", "CH"]


@pytest.fixture
def markers(rng):
    t = np.arange(90) / 120.0
    base = rng.normal(size=(5, 3)) * 30
    return base + 5 * np.sin(2 * np.pi * 3 * t)[:, None, None] * rng.normal(size=(1, 5, 3))


def test_c3d_reopens_with_ezc3d_and_c3d(tmp_path, markers):
    import c3d
    import ezc3d

    path = write_markers_c3d(tmp_path / "m.c3d", markers, LABELS)
    e = ezc3d.c3d(str(path))
    pe = np.transpose(e["data"]["points"][:3], (2, 1, 0))
    assert [s.strip() for s in e["parameters"]["POINT"]["LABELS"]["value"]] == LABELS
    assert e["parameters"]["POINT"]["RATE"]["value"][0] == 120.0
    assert e["parameters"]["POINT"]["UNITS"]["value"][0].strip() == "mm"
    with open(path, "rb") as fh, warnings.catch_warnings():
        warnings.filterwarnings("ignore", "No analog data", UserWarning)  # markers only
        reader = c3d.Reader(fh)
        assert [s.strip() for s in reader.point_labels] == LABELS
        assert reader.point_rate == 120.0
        pc = np.stack([pts[:, :3] for _, pts, _ in reader.read_frames()])
    np.testing.assert_allclose(pe, markers, atol=2e-5)
    np.testing.assert_allclose(pc, pe, atol=1e-9)


def test_csv_layout(tmp_path, markers):
    path = write_markers_csv(tmp_path / "m.csv", markers, LABELS)
    header = path.read_text().splitlines()[0].split(",")
    assert header[:5] == ["frame", "time", "UL_X", "UL_Y", "UL_Z"] and len(header) == 17
    data = np.loadtxt(path, delimiter=",", skiprows=1)
    np.testing.assert_array_equal(data[:, 0], np.arange(90))
    np.testing.assert_allclose(data[:, 1], np.arange(90) / 120.0, atol=1e-6)
    np.testing.assert_allclose(data[:, 2:].reshape(90, 5, 3), markers, atol=5e-5)
    with pytest.raises(ParameterError, match="points"):
        write_markers_csv(tmp_path / "x.csv", markers, LABELS[:4])


def motion(rng, t_n=120, rank=6):
    mesh = load_face_mesh()
    modes = rng.normal(size=(rank, len(mesh.vertices), 3))
    coef = np.cumsum(rng.normal(size=(t_n, rank)), axis=0) * 0.2
    return mesh, mesh.vertices + np.einsum("tk,kvd->tvd", coef, modes)


def test_pca_reconstruction_within_the_stated_tolerance(rng):
    mesh, traj = motion(rng)
    traj = traj + rng.normal(scale=1e-3, size=traj.shape)  # a small full-rank tail
    targets, weights, explained = pca_morph_targets(traj, mesh.vertices, variance=0.999)
    assert explained >= 0.999 and len(targets) <= 32
    assert np.abs(weights).max() == pytest.approx(1.0)
    d = traj - mesh.vertices
    resid = d - np.einsum("tk,kvd->tvd", weights, targets)
    # the discarded energy is at most 0.1 % of the motion's
    assert np.sum(resid**2) <= (1 - 0.999) * np.sum(d**2) * (1 + 1e-9)
    exact, w6, _ = pca_morph_targets(traj, mesh.vertices, variance=1.0, max_targets=200)
    np.testing.assert_allclose(np.einsum("tk,kvd->tvd", w6, exact), d, atol=1e-9)


def test_glb_reopens_with_trimesh_and_pygltflib(tmp_path, rng):
    import pygltflib
    import trimesh

    mesh, traj = motion(rng, t_n=121)
    info = write_glb(tmp_path / "face.glb", traj, mesh.faces, neutral=mesh.vertices,
                     sample_rate=30.0)
    scene = trimesh.load(tmp_path / "face.glb")
    (geom,) = scene.geometry.values()
    assert len(geom.vertices) == len(mesh.vertices) and len(geom.faces) == len(mesh.faces)
    np.testing.assert_allclose(np.asarray(geom.vertices) * 1e3, mesh.vertices, atol=1e-3)

    g = pygltflib.GLTF2().load(str(tmp_path / "face.glb"))
    prim = g.meshes[0].primitives[0]
    # six components, each as a + and a - target with weights in [0, 1] (Blender clamps)
    assert info["components"] == 6 and len(prim.targets) == info["targets"] == 12
    assert g.meshes[0].extras["targetNames"][:3] == ["pc00+", "pc00-", "pc01+"]
    sampler = g.animations[0].samplers[0]
    times = g.accessors[sampler.input]
    assert times.min == [0.0] and times.max[0] == pytest.approx(1.0, abs=1e-6)  # 120/120 s
    assert g.animations[0].channels[0].target.path == "weights"
    blob = g.binary_blob()

    def read(acc_index, dtype, shape):
        acc = g.accessors[acc_index]
        view = g.bufferViews[acc.bufferView]
        raw = blob[view.byteOffset:view.byteOffset + view.byteLength]
        return np.frombuffer(raw, dtype=dtype).reshape(shape)

    n_t, k, n_v = times.count, len(prim.targets), len(mesh.vertices)
    w = read(sampler.output, np.float32, (n_t, k))
    assert w.min() >= 0.0 and w.max() <= 1.0
    assert (w.reshape(n_t, 6, 2).min(axis=2) == 0).all()  # one of each pair is 0
    tg = np.stack([read(t["POSITION"], np.float32, (n_v, 3)) for t in prim.targets]) * 1e3
    base = read(prim.attributes.POSITION, np.float32, (n_v, 3)) * 1e3
    recon = base + np.einsum("tk,kvd->tvd", w, tg)
    # every 4th 120 Hz frame is a 30 Hz sample; float32 storage limits the match
    np.testing.assert_allclose(recon, traj[::4], atol=1e-3 * (1 + np.abs(traj).max() / 1e3))


def test_glb_animation_ends_at_the_last_frame_and_carries_colours(tmp_path, rng):
    import pygltflib

    mesh, traj = motion(rng, t_n=131)  # 130/120 s: between two 30 Hz samples
    colours = rng.uniform(size=mesh.vertices.shape)
    info = write_glb(tmp_path / "face.glb", traj, mesh.faces, neutral=mesh.vertices,
                     colours=colours)
    assert info["times"][-1] == pytest.approx(130 / 120)
    assert np.all(np.diff(info["times"]) > 0)
    g = pygltflib.GLTF2().load(str(tmp_path / "face.glb"))
    prim = g.meshes[0].primitives[0]
    acc = g.accessors[prim.attributes.COLOR_0]
    view = g.bufferViews[acc.bufferView]
    raw = g.binary_blob()[view.byteOffset:view.byteOffset + view.byteLength]
    np.testing.assert_allclose(np.frombuffer(raw, np.float32).reshape(-1, 3), colours,
                               atol=1e-7)
    assert g.materials[0].pbrMetallicRoughness.baseColorFactor == [1.0, 1.0, 1.0, 1.0]


def test_glb_from_keyframes_equals_glb_from_every_frame(tmp_path, rng):
    from talkface.synthesis.export import glb_key_frames

    mesh, traj = motion(rng, t_n=131)
    idx, times = glb_key_frames(len(traj))
    assert idx[-1] == 130 and np.allclose(times[:-1] * 120, idx[:-1])  # every 4th, and the end
    full = write_glb(tmp_path / "a.glb", traj, mesh.faces, neutral=mesh.vertices)
    keys = write_glb(tmp_path / "b.glb", traj[idx], mesh.faces, neutral=mesh.vertices,
                     times=times)
    np.testing.assert_array_equal(full["times"], keys["times"])
    np.testing.assert_allclose(full["weights"], keys["weights"], atol=1e-12)
    with pytest.raises(ParameterError, match="times"):
        write_glb(tmp_path / "c.glb", traj[idx], mesh.faces, times=times[::-1])


class Lazy:
    """A lazy frame source over an array that records which frames were asked for."""

    def __init__(self, frames):
        self.frames, self.asked = frames, []

    def __len__(self):
        return len(self.frames)

    def __getitem__(self, index):
        self.asked.extend(np.atleast_1d(index).tolist())
        return self.frames[index]


def test_glb_from_a_lazy_source_fetches_only_keyframes(tmp_path, rng, monkeypatch):
    import talkface.synthesis.export as export

    mesh, traj = motion(rng, t_n=121)
    full = write_glb(tmp_path / "a.glb", traj, mesh.faces, neutral=mesh.vertices)
    lazy = Lazy(traj)
    again = write_glb(tmp_path / "b.glb", lazy, mesh.faces, neutral=mesh.vertices)
    np.testing.assert_allclose(again["weights"], full["weights"], atol=1e-12)
    assert set(lazy.asked) <= set(range(0, 121, 4))  # the 30 Hz keys of a 120 Hz trajectory
    # long animations: components from a spread subset of keys, every key projected
    monkeypatch.setattr(export, "PCA_MAX_KEYS", 12)
    monkeypatch.setattr(export, "PCA_BLOCK", 5)
    capped = write_glb(tmp_path / "c.glb", Lazy(traj), mesh.faces, neutral=mesh.vertices)
    assert capped["components"] <= 12 and capped["explained"] > 0.99
    assert 0 <= capped["weights"].min() and capped["weights"].max() <= 1 + 1e-12
