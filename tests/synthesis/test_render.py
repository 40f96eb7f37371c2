"""Headless rendering and MP4 with speech (moderngl + EGL, bundled ffmpeg)."""

from __future__ import annotations

import numpy as np
import pytest

from talkface.errors import DataError, ParameterError
from talkface.synthesis.mesh import deform_face, load_face_mesh, load_face_rig
from talkface.synthesis.render import (
    Renderer,
    probe_media,
    render_png,
    render_video,
    video_frame_indices,
)

pytest.importorskip("moderngl")
pytest.importorskip("imageio_ffmpeg")


@pytest.fixture(scope="module")
def face():
    mesh, rig = load_face_mesh(), load_face_rig()
    k0 = rig.keypoints(mesh.vertices)
    return mesh, rig, k0


def open_mouth(face, amount):
    """Pull the lower lip, chin and sulcus down by ``amount`` mm (surface-distance RBF)."""
    mesh, rig, k0 = face
    k = k0.copy()
    for name, share in (("LL", 1.0), ("LLL", 0.9), ("LLR", 0.9), ("MLS", 0.9), ("CH", 0.8)):
        k[rig.names.index(name), 1] -= share * amount
    return deform_face(mesh, rig, k0, k[None])[0]


def test_an_open_mouth_shows_its_inside_not_the_background(face):
    from talkface.synthesis.render import BACKGROUND, PART_COLOURS

    mesh, rig, k0 = face
    opened = open_mouth(face, 10.0)
    with Renderer(mesh.faces, mesh.vertices, width=256, height=256, part=mesh.part) as r:
        img = r.render(opened).astype(float) / 255
        # where the mouth is open: the pixel between the two lips' midline key points
        i = {n: k for k, n in enumerate(rig.names)}
        mid = 0.5 * (opened[rig.triangles[i["UL"], 0]] + opened[rig.triangles[i["LL"], 0]])
        clip = r.proj @ r.view @ np.r_[mid, 1.0]
        x, y = clip[:2] / clip[3]
        px = img[int(round((1 - y) / 2 * 255)), int(round((x + 1) / 2 * 255))]
    assert np.abs(px - np.asarray(BACKGROUND) ** (1 / 1.2)).sum() > 0.15  # not see-through
    # the inside's red (cavity, tongue), not skin: lit lip skin has red / green about 1.2
    # (the Euclidean kernel, which keeps the mouth shut, gives 1.23 here; the open mouth 1.8)
    assert px[0] > 1.5 * px[1]
    assert px.sum() < np.asarray(PART_COLOURS[0]).sum()


def test_frame_is_lit_and_the_mouth_shows(face):
    mesh = face[0]
    with Renderer(mesh.faces, mesh.vertices, width=256, height=256) as r:
        closed = r.render(mesh.vertices).astype(float)
        opened = r.render(open_mouth(face, 10.0)).astype(float)
    assert r.backend == "egl"
    assert closed.shape == (256, 256, 3)
    face_px = np.abs(closed - closed[0, 0]).sum(axis=2) > 30  # not background
    assert 0.3 < face_px.mean() < 0.9
    assert closed[face_px].std() > 10  # shaded, not a flat silhouette
    diff = np.abs(opened - closed).sum(axis=2) > 30
    rows = np.flatnonzero(diff.any(axis=1))
    assert diff.sum() > 200 and rows.min() > 256 * 0.4  # the change is below the eyes


def test_render_png(tmp_path, face):
    from matplotlib.image import imread

    mesh = face[0]
    path = render_png(mesh.vertices, mesh.faces, tmp_path / "face.png", size=128,
                      points=face[2])
    img = imread(path)
    assert img.shape[:2] == (128, 128) and img.std() > 0.05


def test_matplotlib_fallback_renders_a_face(face):
    mesh = face[0]
    with Renderer(mesh.faces, mesh.vertices, width=96, height=96, backend="matplotlib") as r:
        img = r.render(mesh.vertices).astype(float)
    assert r.backend == "matplotlib" and img.shape == (96, 96, 3)
    assert (np.abs(img - img[0, 0]).sum(axis=2) > 30).mean() > 0.3


def test_frame_indices_decimate_120_to_30():
    np.testing.assert_array_equal(video_frame_indices(12), [0, 4, 8])
    np.testing.assert_array_equal(video_frame_indices(10, duration=0.2), [0, 4, 8, 9, 9, 9])
    with pytest.raises(ParameterError, match="n_samples"):
        video_frame_indices(0)


def test_video_has_speech_and_matching_durations(tmp_path, face):
    mesh = face[0]
    n = 150  # 1.25 s at 120 Hz
    amount = 6 * np.sin(np.linspace(0, 3 * np.pi, n)) ** 2
    opened = open_mouth(face, 6.0)
    traj = mesh.vertices + (amount / 6)[:, None, None] * (opened - mesh.vertices)
    sr = 16000
    speech = 0.1 * np.sin(2 * np.pi * 220 * np.arange(int(1.3 * sr)) / sr)
    out = render_video(tmp_path / "face.mp4", traj, mesh.faces, audio_samples=speech,
                       audio_rate=sr, size=128, neutral=mesh.vertices, compare=traj[::-1])
    info = probe_media(out)
    assert sorted(k for k, _ in info["streams"]) == ["audio", "video"]
    assert dict(info["streams"]) == {"video": "h264", "audio": "aac"}
    assert info["video_frames"] == 39  # ceil(1.3 s * 30)
    assert abs(info["video_duration"] - 1.3) <= 1 / 30
    assert abs(info["audio_duration"] - 1.3) <= 1 / 30
    assert not list(tmp_path.glob(".face.mp4*"))  # no temporary left behind


def test_failed_video_leaves_no_file(tmp_path, face):
    mesh = face[0]
    with pytest.raises(DataError, match="speech file"):
        render_video(tmp_path / "x.mp4", mesh.vertices[None], mesh.faces,
                     audio=tmp_path / "missing.wav", duration=0.1, size=64)
    assert list(tmp_path.iterdir()) == []


def test_cut_edges_fade_into_the_background():
    from mesh_helpers import grid

    from talkface.synthesis.render import edge_fade

    v, f, idx = grid(21, 21)
    part = np.zeros(len(v), np.int8)
    fade = edge_fade(v, f, part, distance_mm=5.0)
    assert fade[idx[0, 10]] == 1.0 and fade[idx[10, 10]] == 0.0  # the edge, the middle
    assert 0 < fade[idx[2, 10]] < 1 and fade[idx[5, 10]] == 0.0  # smooth, and 5 mm in it's over
    part[idx[10, 10]] = 5  # an inner part never fades
    assert edge_fade(v, f, part, 50.0)[idx[10, 10]] == 0.0
    assert not edge_fade(v, f, part, 0.0).any()


def test_video_from_a_lazy_source_fetches_only_the_frames_it_shows(tmp_path, face):
    mesh = face[0]
    traj = np.repeat(mesh.vertices[None], 24, axis=0)
    traj[:, :, 1] += np.linspace(0, 3, 24)[:, None]

    class Lazy:
        asked: list = []

        def __len__(self):
            return len(traj)

        def __getitem__(self, index):
            self.asked.extend(np.atleast_1d(index).tolist())
            return traj[index]

    src = Lazy()
    out = render_video(tmp_path / "lazy.mp4", src, mesh.faces, size=64, neutral=mesh.vertices,
                       part=mesh.part)
    assert probe_media(out)["video_duration"] == pytest.approx(24 / 120, abs=1 / 30 + 1e-3)
    assert sorted(set(src.asked) - {0}) == [4, 8, 12, 16, 20]  # the 30 fps samples (+ probe)
    with pytest.raises(ParameterError, match="no frames"):
        render_video(tmp_path / "none.mp4", traj[:0], mesh.faces)
