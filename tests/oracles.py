"""Brute-force references for the DBN engine: every joint-state path of a tiny sentence model.

Nothing here shares code with the kernels: the sentence model is turned into dense
``(S,)``, ``(S, S)``, ``(S,)`` log start / transition / final tables and the joint emissions
``(T, S)`` are formed explicitly; then every path with non-zero probability is enumerated
(depth-first over the allowed successors) and its log probability summed term by term.

Also a sampler (ancestral sampling of utterances from a phone DBN set) for recovery tests.
"""

from __future__ import annotations

import itertools

import numpy as np
from scipy.special import logsumexp


def dense_tables(sa) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(log_start (S,), log_trans (S, S), log_final (S,))`` of a SentenceArrays."""
    S = sa.n_states
    A = np.zeros((S, S))
    pred, p = sa.sentence.pred, sa.pred_p
    for i, w in itertools.product(range(S), range(pred.shape[1])):
        if p[i, w] > 0:
            A[pred[i, w], i] += p[i, w]
    with np.errstate(divide="ignore"):
        return np.log(sa.start_p), np.log(A), np.log(sa.final_p)


def joint_log_emissions(sa, la: np.ndarray, lv: np.ndarray) -> np.ndarray:
    """``(T, S)`` joint emission log-likelihoods (Eq. 9), formed explicitly."""
    sen = sa.sentence
    return la[:, sen.audio_col] + lv[:, sen.visual_col]


def all_paths(log_start, log_trans, log_final, log_b, *, final=True):
    """Yield ``(path, log_prob)`` for every path of length T with non-zero probability.

    With ``final=False`` the final weights are ignored (prefix paths, for the causal decoder).
    """
    T, S = log_b.shape
    succ = [np.flatnonzero(np.isfinite(log_trans[j])) for j in range(S)]
    out = []

    def rec(path, lp):
        t = len(path)
        if t == T:
            end = lp + (log_final[path[-1]] if final else 0.0)
            if np.isfinite(end):
                out.append((tuple(path), end))
            return
        j = path[-1]
        for i in succ[j]:
            rec(path + [int(i)], lp + log_trans[j, i] + log_b[t, i])

    for s in np.flatnonzero(np.isfinite(log_start)):
        rec([int(s)], log_start[s] + log_b[0, s])
    return out


def dense_viterbi(sa, la: np.ndarray, lv: np.ndarray) -> tuple[np.ndarray, float]:
    """Best path and its log probability by the textbook max-plus recursion over the dense
    ``(S, S)`` log transition matrix and the explicit ``(T, S)`` joint emissions, every state
    at every frame (no band, no pruning; ties go to the lowest predecessor).  Sentences too long
    to enumerate.  ``(path all -1, -inf)`` if no path of length T ends in a final state."""
    ls, lt, lf = dense_tables(sa)
    lb = joint_log_emissions(sa, la, lv)
    T, S = lb.shape
    delta = ls + lb[0]
    back = np.zeros((T, S), dtype=np.int64)
    for t in range(1, T):
        cand = delta[:, None] + lt  # (from, to)
        back[t] = np.argmax(cand, axis=0)
        delta = cand[back[t], np.arange(S)] + lb[t]
    end = delta + lf
    if not np.isfinite(end.max()):
        return np.full(T, -1), -np.inf
    path = np.empty(T, dtype=np.int64)
    path[-1] = int(np.argmax(end))
    for t in range(T - 1, 0, -1):
        path[t - 1] = back[t, path[t]]
    return path, float(end.max())


def brute_force(sa, la: np.ndarray, lv: np.ndarray) -> dict:
    """Log-likelihood, best path, posteriors and expected transition counts by enumeration.

    Returns
    -------
    dict with ``log_prob``, ``best_path`` (T,), ``best_log_prob``, ``gamma`` (T, S),
    ``xi`` (S, S) expected transition counts, ``n_paths``, ``partial_argmax`` (T,) the argmax of
    the partial forward probability (prefix paths), ``final_count`` (expected final exits).
    """
    ls, lt, lf = dense_tables(sa)
    lb = joint_log_emissions(sa, la, lv)
    T, S = lb.shape
    paths = all_paths(ls, lt, lf, lb)
    lps = np.array([lp for _, lp in paths])
    total = logsumexp(lps)
    w = np.exp(lps - total)
    gamma = np.zeros((T, S))
    xi = np.zeros((S, S))
    for (path, _), wi in zip(paths, w, strict=True):
        gamma[np.arange(T), list(path)] += wi
        for a, b in itertools.pairwise(path):
            xi[a, b] += wi
    best = int(np.argmax(lps))
    partial = np.zeros(T, dtype=int)
    for t in range(1, T + 1):
        pref = all_paths(ls, lt, lf, lb[:t], final=False)
        score = np.full(S, -np.inf)
        for path, lp in pref:
            score[path[-1]] = np.logaddexp(score[path[-1]], lp)
        partial[t - 1] = int(np.argmax(score))
    return {
        "log_prob": float(total),
        "best_path": np.array(paths[best][0]),
        "best_log_prob": float(lps[best]),
        "gamma": gamma,
        "xi": xi,
        "n_paths": len(paths),
        "partial_argmax": partial,
    }


def put_outlier_frame(model, phones, audio, visual, path) -> int:
    """Set the middle frame to the means of a later joint state of ``path``, in place.

    The scaled forward pass flushes the true path at such a frame, so its checks must fail and
    the item be recomputed in the log domain.  Returns the frame.
    """
    sen = model.sentence(phones)
    st = sen.local_states()
    pid = sen.phone_ids[sen.position]
    t = path.size // 2
    nxt = path[np.flatnonzero(path > path[t])[0]]
    audio[t] = model.means_a[pid[nxt], st[nxt, 0]]
    visual[t] = model.means_v[pid[nxt], st[nxt, 1]]
    return t


def sample_utterance(model, phones, rng: np.random.Generator, *, max_frames: int = 100000):
    """Ancestral sample of an utterance from a PhoneDBNSet.

    Returns
    -------
    audio (T, D_a), visual (T, D_v), path (T,) sentence joint states, segments
    [(phone, start, end_exclusive)] (the phone boundaries of the sampled path).
    """
    sa = model.sentence_arrays(phones)
    ls, lt, lf = dense_tables(sa)
    A = np.exp(lt)
    fin = np.exp(lf)
    S = A.shape[0]
    s = 0
    path = [s]
    while True:
        row = np.append(A[s], fin[s])
        nxt = rng.choice(S + 1, p=row / row.sum())
        if nxt == S:
            break
        s = int(nxt)
        path.append(s)
        if len(path) > max_frames:
            raise RuntimeError("sampling did not terminate")
    path = np.array(path)
    sen = sa.sentence
    st = sen.local_states()
    pid = sen.phone_ids[sen.position[path]]
    ia, iv = st[path, 0], st[path, 1]
    audio = model.means_a[pid, ia] + rng.standard_normal((path.size, model.dims[0])) * np.sqrt(
        model.vars_a[pid, ia])
    visual = model.means_v[pid, iv] + rng.standard_normal((path.size, model.dims[1])) * np.sqrt(
        model.vars_v[pid, iv])
    pos = sen.position[path]
    cuts = np.flatnonzero(np.diff(pos)) + 1
    starts = np.concatenate([[0], cuts])
    ends = np.concatenate([cuts, [path.size]])
    segs = [(phones[pos[a]], int(a), int(b)) for a, b in zip(starts, ends, strict=True)]
    return audio, visual, path, segs


def random_model(kind, phones, n_states=(3, 3), max_async=1, dims=(2, 3), rng=None, *,
                 spread=2.0, var_range=(0.5, 1.5), step_range=(0.2, 0.8)):
    """A PhoneDBNSet of ``kind`` with random parameters (for oracle and sampling tests)."""
    from talkface.dbn import DBNConfig, PhoneDBNSet
    from talkface.dbn.models import factored_arc_probs, free_arc_probs, kron_step_probs

    rng = np.random.default_rng(0) if rng is None else rng
    cfg = DBNConfig(kind=kind, n_states=n_states, max_async=max_async)
    topo = cfg.topology
    P = len(phones)
    Na, Nv = n_states
    Da, Dv = dims
    K = topo.n_states
    nan_c = (np.full((P, Na), np.nan), np.full((P, Nv), np.nan))
    nan_k = np.full((P, K), np.nan)
    if kind == "ihmm":
        ca = rng.uniform(*step_range, size=(P, Na))
        cv = rng.uniform(*step_range, size=(P, Nv))
        sa_, sv_ = kron_step_probs(topo, ca, cv)
        arc = factored_arc_probs(topo, sa_, sv_)
        steps, chains = (sa_, sv_), (ca, cv)
    elif kind == "chmm":
        sa_ = rng.uniform(*step_range, size=(P, K))
        sv_ = rng.uniform(*step_range, size=(P, K))
        arc = factored_arc_probs(topo, sa_, sv_)
        steps, chains = (sa_, sv_), nan_c
    else:
        arc = free_arc_probs(topo, rng.uniform(0.2, 1.0, size=(P, topo.n_arcs)), 0.0)
        steps, chains = (nan_k, nan_k), nan_c
    return PhoneDBNSet(
        cfg, tuple(phones),
        rng.normal(size=(P, Na, Da)) * spread, rng.uniform(*var_range, size=(P, Na, Da)),
        rng.normal(size=(P, Nv, Dv)) * spread, rng.uniform(*var_range, size=(P, Nv, Dv)),
        arc, steps[0], steps[1], chains[0], chains[1],
    )


def restricted_kron(topo, chain_a, chain_v):
    """Kronecker product of the two chain HMMs (with exit as an absorbing extra state),
    restricted to the allowed joint states and arcs, rows renormalised (the I-HMM rule)."""
    def chain_matrix(adv):
        n = adv.size
        A = np.zeros((n, n + 1))
        A[np.arange(n), np.arange(n)] = 1 - adv
        A[np.arange(n), np.arange(1, n + 1)] = adv
        return A

    Aa, Av = chain_matrix(chain_a), chain_matrix(chain_v)
    Na, Nv = chain_a.size, chain_v.size
    full = np.kron(Aa, Av)  # rows (j_a, j_v) over Na*Nv, cols over (Na+1)*(Nv+1)
    K = topo.n_states
    out = np.zeros((K, K + 1))
    for k, (a, v) in enumerate(topo.states):
        row = full[a * Nv + v]
        for k2, (a2, v2) in enumerate(topo.states):
            out[k, k2] = row[a2 * (Nv + 1) + v2]
        out[k, K] = row[Na * (Nv + 1) + Nv]  # both chains past their last state: the exit
    out *= topo.allowed_transitions
    return out / out.sum(axis=1, keepdims=True)


def scipy_row_optimum(codes, counts, floor=0.0):
    """Independent ML of one factored (C-HMM) transition row over ``(p_a, p_v)``.

    BFGS on their logits (SLSQP with ``a_k >= floor`` as constraints), best of three starts.
    ``codes`` are the arcs' step codes ``2 d_a + d_v``.  Returns ``(nll, arcs)``.
    """
    from scipy.optimize import minimize
    from scipy.special import expit

    da, dv = np.asarray(codes) >> 1, np.asarray(codes) & 1

    def arcs(x):
        x = np.clip(x, -60.0, 60.0)
        pa, pv = expit(x[0]), expit(x[1])
        raw = np.where(da == 1, pa, 1 - pa) * np.where(dv == 1, pv, 1 - pv)
        return raw / raw.sum()

    def nll(x):
        used = counts > 0
        return -float((counts[used] * np.log(np.maximum(arcs(x)[used], 1e-300))).sum())

    best = None
    for x0 in ([0.0, 0.0], [-2.0, 2.0], [2.0, -2.0]):
        if floor > 0:
            cons = [{"type": "ineq", "fun": lambda x: arcs(x) - floor}]
            res = minimize(nll, x0, method="SLSQP", constraints=cons,
                           options={"ftol": 1e-15, "maxiter": 1000})
            if arcs(res.x).min() < floor - 1e-9:
                continue
        else:
            res = minimize(nll, x0, method="BFGS", options={"gtol": 1e-10, "maxiter": 2000})
        if best is None or res.fun < best.fun:
            best = res
    return best.fun, arcs(best.x)


def acoustic_features_exact(y: np.ndarray, sr: int, config) -> dict[str, np.ndarray]:
    """LPCC and LSP frame by frame from first principles (an oracle for the batched path).

    Per frame, independently of talkface's framing code: the centre floor(k sr / rate + 1/2) in
    integers, pre-emphasis and the symmetric window by hand, ``numpy.correlate``, scipy's
    Toeplitz solver for the LPC refined with an extended-precision residual, the LSFs as the
    angles of ``numpy.roots`` of P(z)/(1 + z^-1) and Q(z)/(1 - z^-1) polished by two Newton
    steps, and the cepstral recursion in plain
    Python.  (T, 17) [K, w_1..w_16] and (T, 15) c_1..c_15 for the default order 16.
    """
    import scipy.linalg
    import scipy.signal

    order, n_ceps = config.lpc_order, config.n_lpcc
    length = 2 * int(round(config.window_s * sr / 2.0)) + 1
    half = length // 2
    window = scipy.signal.get_window(config.window, length, fftbins=False)
    emph = np.array(y, dtype=np.float64)
    emph[1:] = emph[1:] - config.preemphasis * np.asarray(y, dtype=np.float64)[:-1]
    n_frames = len(y) * int(config.frame_rate) // sr + 1
    floor = config.noise_floor**2 * float(np.sum(window**2))
    lsp, lpcc = np.zeros((n_frames, order + 1)), np.zeros((n_frames, n_ceps))
    for t in range(n_frames):
        centre = (2 * t * sr + int(config.frame_rate)) // (2 * int(config.frame_rate))
        x = np.zeros(length)
        lo, hi = max(0, centre - half), min(len(y), centre + half + 1)
        x[lo - (centre - half): hi - (centre - half)] = emph[lo:hi]
        x *= window
        r = np.correlate(x, x, mode="full")[length - 1: length + order].copy()
        r[0] = r[0] * (1.0 + config.white_noise_correction) + floor
        sol = scipy.linalg.solve_toeplitz(r[:-1], -r[1:])
        # two steps of iterative refinement with the residual in extended precision, so the
        # oracle's own error stays far below the tolerance even for sharp resonances
        big = scipy.linalg.toeplitz(r[:-1]).astype(np.longdouble)
        for _ in range(2):
            res = (big @ sol.astype(np.longdouble) + r[1:].astype(np.longdouble))
            sol = sol - scipy.linalg.solve_toeplitz(r[:-1], res.astype(np.float64))
        a = np.concatenate([[1.0], sol])
        lsp[t, 0] = np.sqrt(r @ a)
        ext = np.concatenate([a, [0.0]])
        angles = []
        for poly, trivial in ((ext + ext[::-1], [1.0, 1.0]), (ext - ext[::-1], [1.0, -1.0])):
            core = np.polydiv(poly, trivial)[0]
            z = np.roots(core)
            for _ in range(2):
                z = z - np.polyval(core, z) / np.polyval(np.polyder(core), z)
            angles += [w for w in np.angle(z) if w > 0]
        lsp[t, 1:] = np.sort(angles)
        c = [0.0] * (n_ceps + 1)
        for n in range(1, n_ceps + 1):
            an = a[n] if n <= order else 0.0
            c[n] = -an - sum(k * c[k] * (a[n - k] if n - k <= order else 0.0)
                             for k in range(1, n)) / n
        lpcc[t] = c[1:]
    return {"lsp": lsp, "lpcc": lpcc}
