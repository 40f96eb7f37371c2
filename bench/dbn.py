"""Speed of the DBN engine on the paper-scale job, against hmmlearn measured in the same run.

The workload (Sec. 4.1 of the paper): 320 utterances, about 95 k frames at 120 Hz, 30 phones
per utterance out of 41, [N_a, N_v] = [3, 3] with maximum asynchrony 2 (9 joint states per
phone, hence 270-state sentence models), 15 audio (LPCC) + 20 visual (V_RPC) dimensions.
Features are sampled from a random C-HMM phone set along plausible state paths, so posteriors
are as concentrated as on real data.  ``--quick`` runs a fixed fraction (1/8) of the job and
scales the times up to the full job.

What is timed (one core: BLAS threads are pinned to 1 before numpy is imported; CPU time of
this process, ``time.process_time``, so that other jobs on a shared machine do not count; best
of 3 runs for talkface, of 2 for hmmlearn):

* **E-step**: talkface's training E-step (``talkface.dbn.training.estep_chunk``: emission
  tables, the *safe* scaled banded forward-backward, i.e. with an upper bound of the forward
  mass it dropped checked and the item recomputed in the log domain where the bound exceeds
  1e-12 of p(O) (docs/dbn.md),
  occupancies, expected arc counts, Gaussian moments)
  over every utterance of the job, against hmmlearn's ``GaussianHMM._do_estep`` with
  ``implementation="log"`` on the same sentence models written as dense 270 x 270 joint HMMs
  (Gaussian on the concatenated features; diagonal covariances are the product of Eq. 9).
  hmmlearn runs on a subset of utterances and its time is scaled by frames to the full job.
* **Viterbi**: full audio + visual Viterbi, talkface's banded kernel against
  ``GaussianHMM.decode(algorithm="viterbi")``, same subset / scaling.

``--real`` also times the check on the built-in corpus's 320 sentences under the shipped model
(real voices' statistics, where the check's coarse bound is looser than on the sampled features
here and its max-plus recursion runs on nearly every item: the check costs more there).

Correctness: on the hmmlearn subset, talkface's log-likelihood (same model: free end, the last
state absorbing, as hmmlearn has no exit state) must agree with ``GaussianHMM.score`` to 1e-9
relative, and so must the Viterbi log probabilities; the script fails otherwise.

**The arithmetic bound.**  The E-step must at least do its floating-point operations: per frame
and sentence joint state, the forward pass does one multiply-add per predecessor arc plus the
emission product, the multiply by it and the normalisation (sum and scale); the backward pass
one multiply per state for ``b * beta / c``, per arc one multiply and one add for beta and one
multiply-add for the arc count, plus the posterior product and two occupancy adds per state;
the emission tables and the Gaussian moments are matrix products (2 flops per multiply-add,
over the utterance's chain states).  The bound is that flop count, over *every* joint state of
every frame (the banded recursion as defined), divided by this core's measured peak rate (a
single-threaded 1024 x 1024 matrix product, i.e. vectorised FMA throughput).  The reported
ratio says how far the kernel is from it.

The **Viterbi bound** is defined the same way: per frame and joint state one add and one
compare per predecessor arc (max-plus) and two adds for the emission (``la + lv``), over every
joint state, plus the emission tables as a matrix product, at the same peak rate.

What the bounds leave out, and why the ratios stay well above 1 (docs/performance.md has the
measured parts): the kernel only visits each frame's *active window* of the forward pass (the
joint states whose share of the frame's forward mass is above 1e-240; a few phones wide, the
script prints the share) and the states of beta's support whose posterior is above
1e-16 / (T S) inside it, so the recursion itself does far fewer flops than the bound counts;
but the safe kernel's check (the bound of the forward mass it dropped) needs every frame's
largest chain-state log-likelihood and, where that coarse bound is not enough, a max-plus
recursion over every reachable joint state (it may prune nothing), so the emission tables
must be full, and those are (T, 2D) x (2D, ~70) products with D = 15-20 (on data just read
from memory a BLAS runs them at about half the 1024 x 1024 peak).  What remains is latency- and
gather-bound (per-state gathers of the tied emissions, the exps of the window's chain
positions, vectorised but a dozen values per frame and stream, loops a few dozen states
long), far from FMA speed.

Output ends with exactly the five lines the team's checks read (numbers measured)::

    E-step speedup vs hmmlearn: 1012.9x
    Viterbi speedup vs hmmlearn: 208.9x
    E-step seconds for the full job: 0.08
    E-step ratio to the arithmetic bound: 2.3x
    Viterbi ratio to the arithmetic bound: 4.4x
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402

import numpy as np  # noqa: E402

from talkface.dbn import (  # noqa: E402
    DBNConfig,
    PhoneDBNSet,
    decoding,  # noqa: E402
)
from talkface.dbn.models import factored_arc_probs  # noqa: E402
from talkface.dbn.training import estep_chunk  # noqa: E402

N_UTT, N_FRAMES, PHONES_PER_UTT, N_PHONES = 320, 95_000, 30, 41
D_A, D_V = 15, 20
REPEATS = 5  # talkface timings: best of 5 (CPU time of this process)
HMMLEARN_REPEATS = 2  # hmmlearn: best of 2 per utterance


def build_model(rng: np.random.Generator) -> PhoneDBNSet:
    cfg = DBNConfig(kind="chmm", n_states=(3, 3), max_async=2)
    topo = cfg.topology
    P, K = N_PHONES, topo.n_states
    step_a = rng.uniform(0.2, 0.6, size=(P, K))
    step_v = rng.uniform(0.2, 0.6, size=(P, K))
    nan = (np.full((P, 3), np.nan), np.full((P, 3), np.nan))
    return PhoneDBNSet(
        cfg, tuple(f"p{i:02d}" for i in range(P)),
        rng.normal(size=(P, 3, D_A)), rng.uniform(0.3, 1.0, size=(P, 3, D_A)),
        rng.normal(size=(P, 3, D_V)), rng.uniform(0.3, 1.0, size=(P, 3, D_V)),
        factored_arc_probs(topo, step_a, step_v), step_a, step_v, *nan,
    )


def build_corpus(model: PhoneDBNSet, n_utt: int, rng: np.random.Generator):
    """Utterances of about N_FRAMES / N_UTT frames, features sampled along a state path."""
    utts = []
    per_utt = N_FRAMES / N_UTT
    for _ in range(n_utt):
        ids = rng.integers(0, N_PHONES, size=PHONES_PER_UTT)
        T = int(rng.integers(int(per_utt * 0.8), int(per_utt * 1.2) + 1))
        # Phone durations >= 3 frames summing to T; inside a phone the audio chain is split
        # uniformly and the visual chain leads it by a frame or two (within the band).
        extra = rng.multinomial(T - 3 * PHONES_PER_UTT, np.full(PHONES_PER_UTT, 1 / PHONES_PER_UTT))
        dur = 3 + extra
        pid, ia, iv = [], [], []
        for p, d in zip(ids, dur, strict=True):
            t = np.arange(d)
            a = np.minimum(t * 3 // d, 2)
            v = np.minimum((t + 1) * 3 // d, 2)
            pid.append(np.full(d, p))
            ia.append(a)
            iv.append(np.clip(v, a - 2, a + 2))
        pid, ia, iv = np.concatenate(pid), np.concatenate(ia), np.concatenate(iv)
        audio = model.means_a[pid, ia] + rng.standard_normal((T, D_A)) * np.sqrt(
            model.vars_a[pid, ia])
        visual = model.means_v[pid, iv] + rng.standard_normal((T, D_V)) * np.sqrt(
            model.vars_v[pid, iv])
        utts.append((audio, visual, [model.phones[i] for i in ids], ids))
    return utts


def payload(model: PhoneDBNSet) -> dict:
    topo = model.topology
    return {"n_audio": topo.n_audio, "n_visual": topo.n_visual, "max_async": topo.max_async,
            "weights": model.config.stream_weights, "means_a": model.means_a,
            "vars_a": model.vars_a, "means_v": model.means_v, "vars_v": model.vars_v,
            "arc_p": model.arc_p}


def talkface_estep(model: PhoneDBNSet, utts) -> tuple[float, float]:
    items = [(i, a, v, ids) for i, (a, v, _, ids) in enumerate(utts)]
    pl = payload(model)
    estep_chunk(pl, items[:2], "bw")  # compile / warm caches
    best = np.inf
    for _ in range(REPEATS):
        t0 = time.process_time()
        st = estep_chunk(pl, items, "bw")
        best = min(best, time.process_time() - t0)
    return best, st.log_prob


def talkface_viterbi(model: PhoneDBNSet, utts) -> float:
    for a, v, ph, _ in utts[:2]:
        model.decode(a, ph, v)
    best = np.inf
    for _ in range(REPEATS):
        t0 = time.process_time()
        for a, v, ph, _ in utts:
            model.decode(a, ph, v)
        best = min(best, time.process_time() - t0)
    return best


def check_cost(model: PhoneDBNSet, utts) -> tuple[float, float, int]:
    """CPU time of the forward-backward alone, checked and unchecked, and the number of
    utterances the checks sent to the log domain."""
    prepared = []
    for a, v, ph, _ in utts:
        sa = model.sentence_arrays(ph)
        prepared.append((sa, *model.emission_tables(sa.sentence, a, v)))
    return _checked_and_unchecked(prepared, model.arc_p.size)


def real_check_cost() -> tuple[float, float, int, int] | None:
    """:func:`check_cost` on the built-in corpus's 320 sentences under the shipped model
    (``None`` where either is absent): real voices' statistics, where the check's coarse bound
    is looser (4.9 nats per frame of slack against 1.2 on this script's sampled features), so
    its max-plus recursion runs on nearly every item.  Returns (safe s, unchecked s, items,
    items recomputed in the log domain)."""
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent
    corpus, model_dir = root / "data" / "vtl-de", root / "data" / "models" / "chmm-3x3-a1"
    if not ((corpus / "corpus.toml").is_file() and (model_dir / "model.json").is_file()):
        return None
    from talkface.corpus import load_corpus
    from talkface.features.pipeline import corpus_features
    from talkface.model import TalkingFaceModel, visual_stream

    tf = TalkingFaceModel.load(model_dir)
    feats, _, _ = corpus_features(load_corpus(corpus))
    dbn, fe = tf.dbn, tf.front_end
    prepared = []
    for f in feats.values():
        vis = visual_stream(tf.transform.transform(fe.lsp(f.lsp), f.vdisp), tf.visual_deltas)
        sa = dbn.sentence_arrays([p for p, _, _ in f.segments])
        prepared.append((sa, *dbn.emission_tables(sa.sentence, fe.lpcc(f.lpcc), vis)))
    safe, unchecked, fell_back = _checked_and_unchecked(prepared, dbn.arc_p.size)
    return safe, unchecked, len(prepared), fell_back


def _checked_and_unchecked(prepared, n_flat: int) -> tuple[float, float, int]:
    ws = decoding.Workspace()
    times = {}
    fell_back = 0
    for check in (True, False):
        best = np.inf
        for _ in range(REPEATS):
            t0 = time.process_time()
            for sa, la, lv in prepared:
                r = decoding.forward_backward(sa, la, lv, n_flat_arcs=n_flat, store_gamma=False,
                                              accumulate=True, check=check, workspace=ws)
                fell_back += check and r.log_domain
            best = min(best, time.process_time() - t0)
        times[check] = best
    return times[True], times[False], fell_back // REPEATS


def dense_hmm(model: PhoneDBNSet, phones):
    """The sentence model as an hmmlearn GaussianHMM (free end, like talkface's free_end)."""
    from hmmlearn.hmm import GaussianHMM

    sa = model.sentence_arrays(phones, free_end=True)
    sen = sa.sentence
    S = sen.n_states
    A = np.zeros((S, S))
    for w in range(sen.pred.shape[1]):
        np.add.at(A, (sen.pred[:, w], np.arange(S)), sa.pred_p[:, w])
    st = sen.local_states()
    pid = sen.phone_ids[sen.position]
    h = GaussianHMM(n_components=S, covariance_type="diag", implementation="log",
                    init_params="", params="stmc")
    h.n_features = D_A + D_V
    h.startprob_ = sa.start_p
    h.transmat_ = A
    h.means_ = np.hstack([model.means_a[pid, st[:, 0]], model.means_v[pid, st[:, 1]]])
    h.covars_ = np.hstack([model.vars_a[pid, st[:, 0]], model.vars_v[pid, st[:, 1]]])
    return h, sa


def check_and_time_hmmlearn(model: PhoneDBNSet, subset):
    worst = 0.0
    worst_vit = 0.0
    t_e = t_v = 0.0
    for a, v, ph, _ in subset:
        h, sa = dense_hmm(model, ph)
        X = np.hstack([a, v])
        la, lv = model.emission_tables(sa.sentence, a, v)
        ours = decoding.forward_backward(sa, la, lv, store_gamma=False).log_prob
        path, ours_vit = decoding.viterbi_path(sa, la, lv)
        with warnings.catch_warnings(), np.errstate(divide="ignore"):
            warnings.simplefilter("ignore", RuntimeWarning)
            theirs = h.score(X)
            be = bv = np.inf
            for _ in range(HMMLEARN_REPEATS):
                t0 = time.process_time()
                h._do_estep(X, None)
                be = min(be, time.process_time() - t0)
                t0 = time.process_time()
                theirs_vit, _ = h.decode(X, algorithm="viterbi")
                bv = min(bv, time.process_time() - t0)
            t_e += be
            t_v += bv
        worst = max(worst, abs(ours - theirs) / abs(theirs))
        worst_vit = max(worst_vit, abs(ours_vit - theirs_vit) / abs(theirs_vit))
    return worst, worst_vit, t_e, t_v


def peak_flops() -> float:
    n = 1024
    a = np.random.default_rng(0).random((n, n))
    a @ a
    best = np.inf
    for _ in range(7):
        t0 = time.process_time()
        a @ a
        best = min(best, time.process_time() - t0)
    return 2 * n**3 / best


def estep_flops(model: PhoneDBNSet, utts) -> float:
    total = 0.0
    for a, _, ph, _ in utts:
        sen = model.sentence(ph)
        sa = model.sentence_arrays(ph)
        T, S = a.shape[0], sen.n_states
        arcs = int((sa.pred_p > 0).sum())
        per_frame = (2 * arcs + 4 * S) + (1 * S + 4 * arcs + 3 * S)
        total += T * per_frame + 2 * _emission_flops(sen, T)  # emission tables and moments
    return total


def _emission_flops(sen, T: int) -> float:
    """One (T, 2D) x (2D, S_chain) product per stream: 2 flops per multiply-add."""
    return 2 * T * (2 * sen.audio_states.size * D_A + 2 * sen.visual_states.size * D_V)


def viterbi_flops(model: PhoneDBNSet, utts) -> float:
    total = 0.0
    for a, _, ph, _ in utts:
        sen = model.sentence(ph)
        sa = model.sentence_arrays(ph)
        T, S = a.shape[0], sen.n_states
        arcs = int((sa.pred_p > 0).sum())
        total += T * (2 * arcs + 2 * S) + _emission_flops(sen, T)
    return total


def active_fraction(model: PhoneDBNSet, utts) -> float:
    """Share of (frame, joint state) pairs inside the forward pass's active windows."""
    inside = total = 0
    ws = decoding.Workspace()
    for a, v, ph, _ in utts:
        sa = model.sentence_arrays(ph)
        la, lv = model.emission_tables(sa.sentence, a, v)
        T, S = a.shape[0], sa.n_states
        decoding.run_scaled(sa, ws, la, lv, check=False, backward=False)
        lo = ws.get("lo", (T,), dtype=np.int64)
        hi = ws.get("hi", (T,), dtype=np.int64)
        inside += int((hi - lo + 1).sum())
        total += T * S
    return inside / total


def estep_parts(model: PhoneDBNSet, utts) -> dict[str, float]:
    """CPU seconds of the E-step's parts over ``utts`` (best of REPEATS each, interleaved).

    The emission tables are ``[x*x, x]`` and ``kernels.table_into`` (product, constants) on
    the sentence's columns gathered beforehand.  The kernel (``kernels.scaled_fb``, called
    directly with its arguments built beforehand, so no Python around it is timed, each item
    right after its tables as in the E-step: tables plus kernel, minus tables) runs with its
    flags switched: forward alone, forward + the check (the bound of the dropped forward mass:
    its records and, where needed, a max-plus sweep over the reachable joint states), forward
    + backward (beta only), forward + backward + statistics (arc counts, Gaussian moments),
    everything.  ``estep_chunk`` minus both is the rest: per item, its sentence structure and
    arrays, the column gathers and the one compiled call.
    """
    from talkface.dbn import kernels
    from talkface.dbn.emissions import augment, gaussian_table
    from talkface.dbn.kernels import table_into
    from talkface.dbn.training import _columns

    Wa, ca = gaussian_table(model.means_a, model.vars_a)
    Wv, cv = gaussian_table(model.means_v, model.vars_v)
    sas = [model.sentence_arrays(ph) for _, _, ph, _ in utts]
    cols = [_columns(Wa, ca, Wv, cv, sa.sentence) for sa in sas]
    # One set of buffers for every item, as the E-step's workspace (per-item arrays would be
    # timed out of cache).
    T_max = max(a.shape[0] for a, _, _, _ in utts)
    S_max = max(max(c[1].size, c[3].size) for c in cols)
    base = [np.empty(T_max * n) for n in (2 * D_A, 2 * D_V, S_max, S_max)]
    xs = [(base[0][:a.shape[0] * 2 * D_A].reshape(-1, 2 * D_A),
           base[1][:a.shape[0] * 2 * D_V].reshape(-1, 2 * D_V)) for a, _, _, _ in utts]
    tabs = [(base[2][:a.shape[0] * c[1].size].reshape(-1, c[1].size),
             base[3][:a.shape[0] * c[3].size].reshape(-1, c[3].size))
            for (a, _, _, _), c in zip(utts, cols, strict=True)]
    n_flat = model.arc_p.size
    ws = decoding.Workspace()
    P, Na, Nv = model.arc_p.shape[0], model.topology.n_audio, model.topology.n_visual
    totals = (np.zeros(P * Na), np.zeros((P * Na, D_A)), np.zeros((P * Na, D_A)),
              np.zeros(P * Nv), np.zeros((P * Nv, D_V)), np.zeros((P * Nv, D_V)))

    def kernel(check: bool, backward: bool, stats: bool):
        calls = [decoding.scaled_fb_args(sa, ws, la, lv, check=check, backward=backward,
                                         moments=(xa, xv, *totals) if stats else None,
                                         arc_counts=np.zeros(n_flat))
                 for sa, (xa, xv), (la, lv) in zip(sas, xs, tabs, strict=True)]

        def run() -> None:  # each item's tables just before its kernel, as in the E-step
            for u, (xa, xv), c, (la, lv), args in zip(utts, xs, cols, tabs, calls, strict=True):
                item_tables(u, xa, xv, c, la, lv)
                kernels.scaled_fb(*args)
        return run

    def item_tables(u, xa, xv, c, la, lv) -> None:
        augment(u[0], xa)
        augment(u[1], xv)
        table_into(xa, c[0], c[1], 1.0, la)
        table_into(xv, c[2], c[3], 1.0, lv)

    def tables() -> None:
        for u, (xa, xv), c, (la, lv) in zip(utts, xs, cols, tabs, strict=True):
            item_tables(u, xa, xv, c, la, lv)

    items = [(i, a, v, ids) for i, (a, v, _, ids) in enumerate(utts)]
    pl = payload(model)
    runs = {"forward": kernel(False, False, False), "forward+check": kernel(True, False, False),
            "forward+backward": kernel(False, True, False),
            "forward+backward+stats": kernel(False, True, True),
            "kernel": kernel(True, True, True), "tables": tables,
            "estep": lambda: estep_chunk(pl, items, "bw")}
    best = dict.fromkeys(runs, np.inf)
    for f in runs.values():
        f()
    for _ in range(REPEATS):
        for k, f in runs.items():
            t0 = time.process_time()
            f()
            best[k] = min(best[k], time.process_time() - t0)
    return best


def table_rate(model: PhoneDBNSet, utts) -> float:
    """GFLOP/s of the E-step's emission-table products ((T, 2D) x (2D, S_chain), one per
    stream and utterance) on this core, against :func:`peak_flops`' 1024 x 1024 rate."""
    from talkface.dbn.emissions import augment, gaussian_table

    Wa, _ = gaussian_table(model.means_a, model.vars_a)
    Wv, _ = gaussian_table(model.means_v, model.vars_v)
    pairs = []
    for a, v, ph, _ in utts:
        sen = model.sentence(ph)
        pairs.append((augment(a), np.ascontiguousarray(Wa[:, sen.audio_states])))
        pairs.append((augment(v), np.ascontiguousarray(Wv[:, sen.visual_states])))
    out = [np.empty((x.shape[0], w.shape[1])) for x, w in pairs]
    flops = sum(2 * x.shape[0] * x.shape[1] * w.shape[1] for x, w in pairs)
    best = np.inf
    for _ in range(REPEATS + 2):
        t0 = time.process_time()
        for (x, w), o in zip(pairs, out, strict=True):
            np.matmul(x, w, out=o)
        best = min(best, time.process_time() - t0)
    return flops / best


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="1/8 of the job, times scaled up")
    ap.add_argument("--hmmlearn-utterances", type=int, default=None,
                    help="utterances hmmlearn runs on (default 2 quick, 6 full)")
    ap.add_argument("--seed", type=int, default=2006)
    ap.add_argument("--parts", action="store_true",
                    help="also time the E-step's parts (docs/performance.md)")
    ap.add_argument("--real", action="store_true",
                    help="also time the check on the built-in corpus under the shipped model")
    args = ap.parse_args(argv)
    rng = np.random.default_rng(args.seed)
    fraction = 1 / 8 if args.quick else 1.0
    n_utt = int(round(N_UTT * fraction))
    model = build_model(rng)
    utts = build_corpus(model, n_utt, rng)
    frames = sum(u[0].shape[0] for u in utts)
    scale_full = N_FRAMES / frames
    print(f"workload: {n_utt} utterances, {frames} frames, {PHONES_PER_UTT} phones each, "
          f"[3,3] async 2 -> {model.sentence(utts[0][2]).n_states}-state sentence models, "
          f"{D_A}+{D_V} dims; times scaled x{scale_full:.3f} to the full job "
          f"({N_UTT} utterances, {N_FRAMES} frames)")

    t_estep, _ = talkface_estep(model, utts)
    t_estep_full = t_estep * scale_full
    t_vit_full = talkface_viterbi(model, utts) * scale_full
    print(f"talkface E-step: {t_estep:.3f} s for {frames} frames -> {t_estep_full:.3f} s full job")
    print(f"talkface Viterbi: {t_vit_full:.3f} s full job")
    t_safe, t_unchecked, fell_back = check_cost(model, utts)
    extra = 100 * (t_safe / t_unchecked - 1)
    print(f"forward-backward alone: safe {t_safe * scale_full:.3f} s, unchecked scaled "
          f"{t_unchecked * scale_full:.3f} s full job (checks +{extra:.0f}%); {fell_back} of "
          f"{n_utt} utterances recomputed in the log domain")
    if args.real:
        real = real_check_cost()
        if real is None:
            print("built-in corpus or shipped model absent: no real-voice check cost")
        else:
            r_safe, r_unchecked, n_real, r_fell = real
            print(f"built-in corpus under the shipped model ({n_real} utterances, real voices' "
                  f"statistics): forward-backward safe {r_safe:.3f} s, unchecked "
                  f"{r_unchecked:.3f} s (checks +{100 * (r_safe / r_unchecked - 1):.0f}%); "
                  f"{r_fell} recomputed in the log domain")

    n_h = args.hmmlearn_utterances or (2 if args.quick else 6)
    subset = utts[:n_h]
    h_frames = sum(u[0].shape[0] for u in subset)
    worst, worst_vit, t_e, t_v = check_and_time_hmmlearn(model, subset)
    print(f"log-likelihood vs hmmlearn (log): worst relative difference {worst:.2e} over "
          f"{n_h} utterances; Viterbi log-probability {worst_vit:.2e}")
    if not (worst <= 1e-9 and worst_vit <= 1e-9):
        print("FAIL: talkface and hmmlearn disagree beyond 1e-9 relative", file=sys.stderr)
        return 1
    h_estep_full = t_e * N_FRAMES / h_frames
    h_vit_full = t_v * N_FRAMES / h_frames
    print(f"hmmlearn E-step: {t_e:.2f} s for {h_frames} frames -> {h_estep_full:.1f} s full job")
    print(f"hmmlearn Viterbi: {t_v:.2f} s for {h_frames} frames -> {h_vit_full:.1f} s full job")

    peak = peak_flops()
    flops = estep_flops(model, utts) * scale_full
    bound = flops / peak
    frac = active_fraction(model, utts[: max(4, len(utts) // 8)])
    vflops = viterbi_flops(model, utts) * scale_full
    vbound = vflops / peak
    print(f"arithmetic bound: {flops / 1e9:.2f} GFLOP at {peak / 1e9:.1f} GFLOP/s "
          f"(1-thread matmul) = {bound:.3f} s")
    print(f"Viterbi arithmetic bound: {vflops / 1e9:.2f} GFLOP = {vbound:.3f} s")
    print(f"active windows: {100 * frac:.1f}% of (frame, joint state) pairs carry forward mass "
          f"above 1e-240 (the recursion skips the rest)")
    if args.parts:
        p = {k: v * scale_full for k, v in estep_parts(model, utts).items()}
        for k in ("forward", "forward+check", "forward+backward", "forward+backward+stats",
                  "kernel"):
            p[k] -= p["tables"]  # timed with each item's tables just before it
        py = p["estep"] - p["tables"] - p["kernel"]
        check = p["forward+check"] - p["forward"]
        rest = p["kernel"] - p["forward+backward+stats"] - check  # the checks in the backward
        print(f"E-step parts (s, full job): emission tables {p['tables']:.3f}; kernel "
              f"{p['kernel']:.3f} = forward {p['forward']:.3f} + exact check "
              f"{check:.3f} + backward {p['forward+backward'] - p['forward']:.3f} + statistics "
              f"{p['forward+backward+stats'] - p['forward+backward']:.3f} + posterior checks "
              f"{rest:.3f}; the rest (sentence arrays, columns, one call per item) "
              f"{py:.3f} (estep_chunk {p['estep']:.3f})")
        rate = table_rate(model, utts)
        print(f"emission-table products run at {rate / 1e9:.1f} GFLOP/s, "
              f"{100 * rate / peak:.0f}% of the 1024 x 1024 peak")
    print(f"E-step speedup vs hmmlearn: {h_estep_full / t_estep_full:.1f}x")
    print(f"Viterbi speedup vs hmmlearn: {h_vit_full / t_vit_full:.1f}x")
    print(f"E-step seconds for the full job: {t_estep_full:.2f}")
    print(f"E-step ratio to the arithmetic bound: {t_estep_full / bound:.1f}x")
    print(f"Viterbi ratio to the arithmetic bound: {t_vit_full / vbound:.1f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
