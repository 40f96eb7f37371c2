"""Speed of the face stage for a 3 s utterance: RBF deformation and rendering, with peers.

Workload: 360 frames of marker motion at 120 Hz (the built-in corpus's first utterance with a
clean head-fixed recording, repeated or cut to 3 s; a synthetic jaw/lip motion if no corpus is
found) driving the built-in face model (2,920 skin vertices, plus teeth, tongue and eyes:
3,426) through its 20 key points; 90 video frames at 30 fps, 512 x 512.

What is timed (one core: BLAS/OpenMP threads pinned to 1 before numpy is imported; best of 3
wall-clock runs, since the GL driver's work is not all in this process's CPU time):

* **deformation**: ``talkface.synthesis.deform.deform`` (batched over frames, Eq. 3-5) of the
  skin for the three kernels, against a plain per-frame numpy loop (per frame: Eq. 5, one
  ``numpy.linalg.solve`` per dimension, the (V, M) kernel matrix and its product with the
  weights). The two must agree to 1e-9 mm or the script fails. The geodesic kernel (what
  ``talkface animate`` uses) is also timed as ``deform_face`` on the whole model (skin, and the
  rigid jaw parts), and the surface distances it needs once per utterance are timed apart.
* **rendering**: ``talkface.synthesis.render.Renderer`` (moderngl + EGL, llvmpipe here), per
  video frame including the per-frame vertex normals, against matplotlib's ``plot_trisurf``
  with its own shading on the same mesh and camera direction (timed on 10 frames).

Run: ``.venv/bin/python bench/synthesis_face.py``. The last two lines are the headline numbers.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ[_var] = "1"

import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

try:  # the environment variables above already pin the pools; this also covers late loads
    from threadpoolctl import threadpool_limits
except ImportError:  # pragma: no cover
    from contextlib import nullcontext as threadpool_limits  # noqa: N813

from talkface.synthesis.deform import DEFAULT_TAU, deform, rbf_sigma_squared  # noqa: E402
from talkface.synthesis.mesh import (  # noqa: E402
    deform_face,
    load_face_mesh,
    load_face_rig,
    markers_to_keypoints,
    skin_distances,
    vertex_normals,
)
from talkface.synthesis.render import Renderer, video_frame_indices  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
N_FRAMES = 360
RATE = 120.0


def workload(mesh, rig):
    """Key points (360, 20, 3) in mesh space from the corpus, else synthetic motion."""
    from talkface.corpus.formats import read_c3d

    for root in (REPO / "data" / "vtl-de", Path("/tmp/c8")):
        utt, neu = root / "truth" / "utt0001.c3d", root / "truth" / "neutral.c3d"
        if not neu.exists():
            neu = root / "neutral.c3d"
        if utt.exists() and neu.exists():
            m, n = read_c3d(utt), read_c3d(neu)
            pts = np.resize(m.points, (N_FRAMES,) + m.points.shape[1:])
            k0, k = markers_to_keypoints(pts, m.labels, n.select(m.labels).mean(0), rig, mesh)
            return k0, k, str(utt)
    k0 = rig.keypoints(mesh.vertices)
    t = np.arange(N_FRAMES) / RATE
    k = np.repeat(k0[None], N_FRAMES, axis=0)
    jaw = 4 + 4 * np.sin(2 * np.pi * 4 * t)
    for name, share in (("LL", 1.0), ("LLL", 0.9), ("LLR", 0.9), ("MLS", 0.9), ("CH", 0.8)):
        k[:, rig.names.index(name), 1] -= share * jaw
    return k0, k, "synthetic jaw motion"


def deform_loop(p0, v0, v, tau, kernel, regularization, dist=None):
    """The peer: Eq. 3-5 frame by frame with plain numpy (same damped solve)."""
    out = np.empty((len(v),) + p0.shape)
    for t in range(len(v)):
        if kernel == "geodesic":  # Eq. 5 on the surface distances, stretched as the chords
            e = np.linalg.norm(v[t][:, None] - v[t][None], axis=2)
            e0 = np.linalg.norm(v0[:, None] - v0[None], axis=2)
            np.fill_diagonal(e0, 1.0)
            g_t = dist.key_key * e / e0
            np.fill_diagonal(g_t, np.inf)
            s = 0.5 / (g_t.min(axis=1) ** 2 / (-2 * np.log(tau)))
            phi = np.exp(-dist.key_key**2 * s[None])
            g = np.exp(-dist.vertex_key**2 * s[None])
        else:
            s = 0.5 / rbf_sigma_squared(v[t:t + 1], tau)[0]
        if kernel == "euclidean":  # one kernel matrix serves all three dimensions
            phi = np.exp(-((v0[:, None] - v0[None]) ** 2).sum(-1) * s[None])
            g = np.exp(-((p0[:, None] - v0[None]) ** 2).sum(-1) * s[None])
        for k in range(3):
            if kernel == "paper":
                phi = np.exp(-((v0[:, None, k] - v0[None, :, k]) ** 2) * s[None])
                g = np.exp(-((p0[:, None, k] - v0[None, :, k]) ** 2) * s[None])
            d = v[t, :, k] - v0[:, k]
            if regularization > 0:
                w = np.linalg.solve(phi.T @ phi + regularization * np.eye(len(v0)), phi.T @ d)
            else:
                w = np.linalg.solve(phi, d)
            out[t, :, k] = p0[:, k] + g @ w
    return out


def best_of(n, fn):
    times = []
    result = None
    for _ in range(n):
        t0 = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - t0)
    return min(times), result


def bench_deformation(mesh, rig, k0, k):
    rates = {}
    skin = mesh.vertices[mesh.skin]
    t0 = time.perf_counter()
    dist = skin_distances(mesh, rig)
    print(f"surface distances (once per utterance): {1e3 * (time.perf_counter() - t0):.0f} ms")
    for kernel, reg in (("paper", 1e-2), ("euclidean", 0.0), ("geodesic", 0.0)):
        d = dist if kernel == "geodesic" else None
        dt, fast = best_of(3, lambda kernel=kernel, reg=reg, d=d: deform(
            skin, k0, k, kernel=kernel, regularization=reg, distances=d))

        dt_loop, slow = best_of(2, lambda kernel=kernel, reg=reg, d=d: deform_loop(
            skin, k0, k[:60], DEFAULT_TAU, kernel, reg, d))
        err = np.abs(fast[:60] - slow).max()
        if err > 1e-9:
            raise SystemExit(f"batched and per-frame deformation disagree by {err:g} mm")
        fps, fps_loop = len(k) / dt, 60 / dt_loop
        print(f"deformation ({kernel:9s}): {fps:7.0f} frames/s batched, {fps_loop:6.0f} frames/s "
              f"per-frame numpy loop ({fps / fps_loop:.1f}x), max difference {err:.1e} mm")
        rates[kernel] = fps
    dt, whole = best_of(3, lambda: deform_face(mesh, rig, k0, k, distances=dist))
    rates["face"] = len(k) / dt
    print(f"deform_face (geodesic skin + rigid jaw parts, {len(mesh.vertices)} vertices): "
          f"{rates['face']:7.0f} frames/s")
    return rates, whole


def bench_egl(mesh, traj):
    idx = video_frame_indices(len(traj))

    def run():
        normals = vertex_normals(traj[idx], mesh.faces)
        for n, i in enumerate(idx):
            r.render(traj[i], normals[n])

    with Renderer(mesh.faces, mesh.vertices, part=mesh.part) as r:
        r.render(mesh.vertices)  # compile shaders, allocate buffers
        dt, _ = best_of(3, run)
    return len(idx) / dt, r.backend


def bench_trisurf(mesh, traj, n=10):
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.colors import LightSource
    from matplotlib.figure import Figure

    ls = LightSource(azdeg=315, altdeg=45)

    def run():
        for i in range(0, 4 * n, 4):
            fig = Figure(figsize=(5.12, 5.12), dpi=100)
            canvas = FigureCanvasAgg(fig)
            ax = fig.add_subplot(projection="3d")
            v = traj[i]
            ax.plot_trisurf(v[:, 0], v[:, 2], v[:, 1], triangles=mesh.faces, color=(0.86, 0.67,
                            0.56), shade=True, lightsource=ls, linewidth=0, antialiased=False)
            ax.view_init(elev=0, azim=-90)
            ax.set_axis_off()
            canvas.draw()
            np.asarray(canvas.buffer_rgba())

    dt, _ = best_of(2, run)
    return n / dt


def main() -> None:
    mesh, rig = load_face_mesh(), load_face_rig()
    k0, k, source = workload(mesh, rig)
    print(f"workload: {N_FRAMES} frames at {RATE:g} Hz ({source}); mesh {len(mesh.vertices)} "
          f"vertices, {len(mesh.faces)} triangles; {k.shape[1]} key points; one core")
    with threadpool_limits(1):
        rates, traj = bench_deformation(mesh, rig, k0, k)
        fps_gl, backend = bench_egl(mesh, traj)
        fps_mpl = bench_trisurf(mesh, traj)
    print(f"rendering: {fps_gl:.1f} frames/s ({backend}, 512x512, normals per frame), "
          f"{fps_mpl:.1f} frames/s matplotlib plot_trisurf ({fps_gl / fps_mpl:.1f}x)")
    print(f"deformation frames per second: {rates['face']:.0f}")
    print(f"rendering frames per second: {fps_gl:.0f}")


if __name__ == "__main__":
    main()
