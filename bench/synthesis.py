"""Speed of synthesis for a 3 s utterance: decoding + inversion, deformation, rendering.

* **decoding + inversion** (one core): audio-only Viterbi over the sentence model's joint
  states, the paper's midpoint spline, Eq. 2 and the neutral face, as ``talkface.model.
  synthesize`` does it, with the shipped C-HMM (data/models/chmm-3x3-a1) on a held-out
  sentence of the built-in corpus stretched or cut to 3 s of features. The peer, measured in
  the same run, is a plain dense log-space Viterbi in numpy over the same sentence model's
  full (S, S) joint transition matrix (what one writes without exploiting the band and the
  tied emissions); both must give the same path.
  Printed as a real-time factor: seconds of computation per second of speech (lower = faster).
* **deformation and rendering**: from ``bench/synthesis_face.py`` (same workload and peers);
  the headline deformation rate is the whole face model (``deform_face``) per second of one
  core's CPU time, against the same function called frame by frame.
* **blendshape solve** (one core): the 20 markers of that workload -> the 52 ARKit weights
  (``talkface.synthesis.blendshapes.solve_weights``, defaults), frames per second; the peer is
  ``scipy.optimize.lsq_linear`` (BVLS) frame by frame on the plain bounded problem (no
  smoothness, lasso, pair or exclusivity terms), against which talkface's solver on the same
  plain problem must agree to 1e-6.
* **face violations** (``talkface.synthesis.facecheck``): frames per 1000 of that workload in
  which the blendshape face (as ``animate`` poses it) and the RBF face break; the figure over
  all 320 truth utterances is ``bench/face_truth.py``'s.

Run: ``.venv/bin/python bench/synthesis.py``; the last three lines are the headline numbers.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ[_var] = "1"

import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))

REPO = Path(__file__).resolve().parents[1]
SECONDS = 3.0


def _deformation_cpu(mesh, rig, k0, k, repeats=5):
    """Frames per CPU-second of deform_face on the whole workload and, the peer, called one
    frame at a time (the same code without batching), best of ``repeats``.  CPU time of this
    single-threaded process, so that other jobs on a shared machine do not count."""
    from talkface.synthesis.mesh import deform_face, skin_distances

    dist = skin_distances(mesh, rig)

    def cpu(fn):
        best = float("inf")
        for _ in range(repeats):
            t0 = time.process_time()
            fn()
            best = min(best, time.process_time() - t0)
        return best

    batched = cpu(lambda: deform_face(mesh, rig, k0, k, distances=dist))
    n = min(60, len(k))
    single = cpu(lambda: [deform_face(mesh, rig, k0, k[t:t + 1], distances=dist)
                          for t in range(n)])
    return len(k) / batched, n / single


def load_workload():
    from talkface.app.demo import default_model_dir
    from talkface.corpus import builtin_corpus_dir, load_corpus
    from talkface.features.pipeline import corpus_features
    from talkface.model import TalkingFaceModel

    model = TalkingFaceModel.load(default_model_dir())
    corpus = load_corpus(builtin_corpus_dir())
    uid = model.meta["held_out"][0]
    f = corpus_features(corpus, ids=[uid])[0][uid]
    T = int(SECONDS * 120)
    reps = int(np.ceil(T / f.n_frames))
    lpcc = np.tile(f.lpcc, (reps, 1))[:T]
    lsp = np.tile(f.lsp, (reps, 1))[:T]
    phones = (f.phones * reps)[: max(3, len(f.phones) * T // (f.n_frames * reps) * reps)]
    return model, lpcc, lsp, phones


def dense_viterbi(log_a: np.ndarray, log_start: np.ndarray, log_final: np.ndarray,
                  log_b: np.ndarray) -> np.ndarray:
    """Textbook log-space Viterbi over a dense (S, S) matrix: (T, S) -> path (T,)."""
    T, S = log_b.shape
    delta = log_start + log_b[0]
    back = np.empty((T, S), dtype=np.int64)
    for t in range(1, T):
        cand = delta[:, None] + log_a
        back[t] = np.argmax(cand, axis=0)
        delta = cand[back[t], np.arange(S)] + log_b[t]
    path = np.empty(T, dtype=np.int64)
    path[-1] = int(np.argmax(delta + log_final))
    for t in range(T - 1, 0, -1):
        path[t - 1] = back[t, path[t]]
    return path


def dense_peer(model, lpcc, phones):
    """The same audio-only decoding with dense matrices (the peer), on the LPCC as the model's
    front end hands them to its decoder (the shipped model normalises them: CMVN)."""
    from talkface.dbn.emissions import log_gaussian_diag

    lpcc = model.front_end.lpcc(lpcc)
    dbn = model.dbn
    sen = dbn.sentence(phones)
    st = sen.local_states()
    pid = dbn.phone_ids(phones)[sen.position]
    S = len(st)
    # dense joint transition matrix of the sentence from the per-phone (K, K + 1) matrices
    K = dbn.topology.n_states
    A = np.full((S, S), -np.inf)
    final = np.full(S, -np.inf)
    for pos, p in enumerate(phones):
        M = dbn.transition_matrix(p)
        base = pos * K
        with np.errstate(divide="ignore"):
            A[base:base + K, base:base + K] = np.log(M[:, :K])
            ex = np.log(M[:, K])
        if pos + 1 < len(phones):
            A[base:base + K, base + K] = ex  # exit -> entry (0, 0) of the next phone
        else:
            final[base:base + K] = ex
    start = np.full(S, -np.inf)
    start[0] = 0.0
    la = np.stack([log_gaussian_diag(lpcc, dbn.means_a[pid[s], st[s, 0]][None],
                                     dbn.vars_a[pid[s], st[s, 0]][None])[:, 0] for s in range(S)],
                  axis=1)
    return dense_viterbi(A, start, final, la)


def bench_blendshapes(mesh, rig, k0, k) -> dict:
    """Blendshape solve speed against lsq_linear, and breakage counts (see the docstring)."""
    from scipy.optimize import lsq_linear

    from talkface.synthesis.blendshapes import LIVE_MM, load_blendshape_face, solve_weights
    from talkface.synthesis.facecheck import check_frames, face_regions, hold_unbroken
    from talkface.synthesis.mesh import deform_face

    face = load_blendshape_face()
    basis = face.marker_basis(rig)
    d = k - k0
    plain = {"smoothness": 0.0, "sparsity": 0.0, "close_le_open": False, "exclusive": False}
    solve_weights(basis, d[:10])  # compile
    best, best_plain = np.inf, np.inf
    for _ in range(5):
        t0 = time.perf_counter()
        w = solve_weights(basis, d)
        best = min(best, time.perf_counter() - t0)
        t0 = time.perf_counter()
        w_plain = solve_weights(basis, d, **plain)
        best_plain = min(best_plain, time.perf_counter() - t0)
    live = np.flatnonzero(np.linalg.norm(basis.reshape(len(basis), -1), axis=1) > LIVE_MM)
    a = basis.reshape(len(basis), -1).T[:, live]
    big = np.vstack([a, np.sqrt(0.1) * np.eye(len(live))])  # the default ridge, 0.1 mm^2
    t0 = time.perf_counter()
    ref = np.stack([lsq_linear(big, np.r_[d[t].ravel(), np.zeros(len(live))], bounds=(0, 1),
                               method="bvls").x for t in range(len(d))])
    t_peer = time.perf_counter() - t0
    diff = float(np.abs(ref - w_plain[:, live]).max())
    if diff > 1e-6:
        raise SystemExit(f"error: the blendshape solver and lsq_linear differ by {diff}")
    regions = face_regions(mesh, rig)
    held, _ = hold_unbroken(face, w, regions)
    n = len(d)
    per_k = {name: 1000.0 * check_frames(v, mesh, regions).broken_frames().sum() / n
             for name, v in (("viol_bs", face.vertices(held)), ("viol_raw", face.vertices(w)),
                             ("viol_rbf", deform_face(mesh, rig, k0, k)))}
    return {"fps": n / best, "fps_plain": n / best_plain, "fps_peer": n / t_peer,
            "diff": diff, "n": n} | per_k


def main() -> int:
    from threadpoolctl import threadpool_limits

    from talkface.model import synthesize

    with threadpool_limits(1):
        model, lpcc, lsp, phones = load_workload()
        synthesize(model, lpcc, lsp, phones)  # compile and warm up
        runs = []
        for _ in range(5):
            t0 = time.perf_counter()
            res = synthesize(model, lpcc, lsp, phones)
            runs.append(time.perf_counter() - t0)
        t_fast = min(runs)
        t0 = time.perf_counter()
        peer_path = dense_peer(model, lpcc, phones)
        t_peer = time.perf_counter() - t0
        same = np.array_equal(peer_path, res.decode.joint_state)
        print(f"decoding + inversion of {len(lpcc)} frames ({SECONDS:g} s, {len(phones)} phones, "
              f"{model.dbn.topology.n_states * len(phones)} joint states): "
              f"{1000 * t_fast:.1f} ms; dense numpy Viterbi alone {1000 * t_peer:.1f} ms "
              f"({t_peer / t_fast:.1f}x slower); same path: {same}")
        if not same:
            print("error: the dense peer found another path", file=sys.stderr)
            return 1
        import synthesis_face as face

        from talkface.synthesis.mesh import load_face_mesh, load_face_rig

        mesh, rig = load_face_mesh(), load_face_rig()
        k0, k, source = face.workload(mesh, rig)
        rates, traj = face.bench_deformation(mesh, rig, k0, k)
        bs = bench_blendshapes(mesh, rig, k0, k)
        fps_face, fps_peer = _deformation_cpu(mesh, rig, k0, k)
        fps_gl, backend = face.bench_egl(mesh, traj)
        fps_mpl = face.bench_trisurf(mesh, traj)
    print(f"rendering: {fps_gl:.1f} frames/s ({backend}, 512x512), {fps_mpl:.1f} frames/s "
          f"matplotlib plot_trisurf ({fps_gl / fps_mpl:.1f}x); workload {source}")
    # the headline deformation is what talkface animate runs: deform_face, geodesic kernel
    print(f"synthesis real-time factor: {t_fast / SECONDS:.4f}")
    print(f"deformation of the whole {len(mesh.vertices)}-vertex face (geodesic skin + rigid jaw "
          f"parts), one core's CPU time: {fps_face:.0f} frames/s batched, {fps_peer:.0f} "
          f"frames/s called frame by frame ({fps_face / fps_peer:.1f}x); wall clock "
          f"{rates['face']:.0f} frames/s at load average {os.getloadavg()[0]:.1f} on "
          f"{os.cpu_count()} cores")
    print(f"deformation frames per second: {fps_face:.0f}")
    print(f"blendshape solve frames per second: {bs['fps']:.0f} (plain bounded problem "
          f"{bs['fps_plain']:.0f}; scipy lsq_linear per frame {bs['fps_peer']:.0f}, "
          f"{bs['fps_plain'] / bs['fps_peer']:.0f}x slower; max weight difference "
          f"{bs['diff']:.1e})")
    print(f"face violations per 1000 frames (blendshape / rbf): {bs['viol_bs']:.1f} / "
          f"{bs['viol_rbf']:.1f} (raw solve {bs['viol_raw']:.1f}; {bs['n']} frames)")
    print(f"rendering frames per second: {fps_gl:.0f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
