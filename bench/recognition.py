"""Phone recognition for speech without labels: accuracy, what it costs the face, and speed.

On the held-out sentences of the shipped C-HMM (data/models/chmm-3x3-a1, never seen in
training) this prints:

* the **phone error rate** of ``talkface.dbn.recognition.recognize_phones`` (Levenshtein
  distance to the corpus labels, over the reference length) with the model's
  training-label bigram, and with a uniform phone loop;
* **what it costs the face**: mean Pearson r and normalised Euclidean distance between the
  synthesised and recorded V_disp (``talkface.evaluation.metrics``) when the synthesis gets the
  true labels, and when it gets the recognised ones (spline and posterior-mean trajectories);
* **speed**: the phone loop against a textbook dense log-space Viterbi over the same composite
  state space (all phones' joint states, an (S, S) matrix with the bigram between exits and
  entries), measured in the same run on the same sentence; both must find the same path score.

Run: ``.venv/bin/python bench/recognition.py``; the last lines are the headline numbers.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ[_var] = "1"

import time  # noqa: E402

import numpy as np  # noqa: E402


def dense_loop_score(dbn, lpcc, bigram, lm_weight):
    """The best phone-loop path score by a dense (S, S) Viterbi (S = phones x joint states)."""
    from talkface.dbn.emissions import chain_log_likelihoods

    P, K = len(dbn.phones), dbn.topology.n_states
    topo = dbn.topology
    A = np.zeros((P, K, K + 1))
    A[:, topo.arcs[:, 0], topo.arcs[:, 1]] = dbn.arc_p
    order = [bigram.phones.index(p) for p in dbn.phones]
    ls, ln, le = bigram.log_probs()
    ls, ln, le = ls[order], ln[np.ix_(order, order)], le[order]
    S = P * K
    with np.errstate(divide="ignore"):
        trans = np.full((S, S), -np.inf)
        for p in range(P):
            trans[p * K:(p + 1) * K, p * K:(p + 1) * K] = np.log(A[p, :, :K])
            for q in range(P):
                cur = trans[p * K:(p + 1) * K, q * K]
                trans[p * K:(p + 1) * K, q * K] = np.logaddexp(
                    cur, np.log(A[p, :, K]) + lm_weight * ln[p, q]) if p == q else \
                    np.log(A[p, :, K]) + lm_weight * ln[p, q]
        start = np.full(S, -np.inf)
        start[::K] = lm_weight * ls
        final = (np.log(A[:, :, K]) + lm_weight * le[:, None]).reshape(S)
    T = len(lpcc)
    n_a = topo.n_audio
    la = chain_log_likelihoods(lpcc, dbn.means_a, dbn.vars_a, np.arange(P * n_a), 1.0, T)
    em = la.reshape(T, P, n_a)[:, :, topo.states[:, 0]].reshape(T, S)
    delta = start + em[0]
    for t in range(1, T):
        delta = (delta[:, None] + trans).max(axis=0) + em[t]
    return float((delta + final).max())


def main() -> int:
    from talkface.app.demo import default_model_dir
    from talkface.corpus import builtin_corpus_dir, load_corpus
    from talkface.dbn.recognition import PhoneBigram, edit_distance, recognize_phones
    from talkface.evaluation.metrics import utterance_metrics
    from talkface.features.pipeline import corpus_features
    from talkface.model import TalkingFaceModel, synthesize

    model = TalkingFaceModel.load(default_model_dir())
    corpus = load_corpus(builtin_corpus_dir())
    ids = list(model.meta["held_out"])
    feats = corpus_features(corpus, ids=ids)[0]
    uniform = PhoneBigram.from_sequences(model.phones, [])
    errs = {"bigram": 0, "uniform": 0}
    n_ref = 0
    scores = {(src, tr): [] for src in ("true", "recognised") for tr in ("spline", "posterior")}
    for uid in ids:
        f = feats[uid]
        ref = f.phones
        n_ref += len(ref)
        # The decoder reads the LPCC as the model's front end hands them over (as animate's
        # recognize_loop does); synthesize applies the front end itself.
        lpcc = model.front_end.lpcc(f.lpcc)
        segs, _ = recognize_phones(model.dbn, lpcc, model.bigram)
        errs["bigram"] += edit_distance(ref, [p for p, _, _ in segs])
        useg, _ = recognize_phones(model.dbn, lpcc, uniform)
        errs["uniform"] += edit_distance(ref, [p for p, _, _ in useg])
        for src, phones in (("true", ref), ("recognised", [p for p, _, _ in segs])):
            for tr in ("spline", "posterior"):
                res = synthesize(model, f.lpcc, f.lsp, phones, method="dbn", trajectory=tr)
                scores[(src, tr)].append(utterance_metrics(res.vdisp, f.vdisp))
    print(f"held-out sentences: {len(ids)} ({n_ref} phones)")
    for name, e in errs.items():
        print(f"phone error rate, {name:7s} loop: {e / n_ref:.3f}")
    for (src, tr), ms in scores.items():
        r = np.mean([m["r"] for m in ms])
        ne = np.mean([m["ne"] for m in ms])
        print(f"face from {src:10s} phones, {tr:9s}: mean r {r:.3f}, mean NE {ne:.3f}")

    f = feats[ids[0]]
    lpcc = model.front_end.lpcc(f.lpcc)
    t0 = time.perf_counter()
    for _ in range(5):
        _, fast = recognize_phones(model.dbn, lpcc, model.bigram)
    t_fast = (time.perf_counter() - t0) / 5
    t0 = time.perf_counter()
    slow = dense_loop_score(model.dbn, lpcc, model.bigram, 5.0)
    t_slow = time.perf_counter() - t0
    if abs(fast - slow) > 1e-6 * abs(slow):
        raise SystemExit(f"phone loop and dense Viterbi disagree: {fast} vs {slow}")
    seconds = f.n_frames / 120
    r_true = np.mean([m["r"] for m in scores[("true", "spline")]])
    r_rec = np.mean([m["r"] for m in scores[("recognised", "spline")]])
    print(f"phone loop {t_fast * 1e3:.1f} ms, dense Viterbi {t_slow * 1e3:.0f} ms for "
          f"{seconds:.2f} s of speech (same score {fast:.3f})")
    print(f"recognition speedup vs dense Viterbi: {t_slow / t_fast:.1f}x")
    print(f"recognition real-time factor: {t_fast / seconds:.4f}")
    print(f"phone error rate: {errs['bigram'] / n_ref:.3f}")
    print(f"r with recognised / true phones (spline): {r_rec:.3f} / {r_true:.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
