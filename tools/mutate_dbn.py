# ruff: noqa: E501  (the mutant table quotes source lines verbatim)
"""Targeted mutation testing of talkface.dbn: does every tests/dbn test catch a broken target?

Each mutant is one small, plausible bug in a dbn module (or in the artefact reader the dbn
model file relies on).  The script copies ``src/`` once into a scratch directory (file times
kept, so numba's cache stays valid for unmutated kernels), applies one mutant at a time, runs
the test files that target it with that copy first on the path, records which tests failed
(junit XML), restores the file, and finally writes a Markdown report: per mutant the tests that
killed it, per test the mutants it killed, and the survivors.  Each mutant runs the target
test files (or single tests, ``file::test``) to the end; ``--first-failure`` stops each run at
its first failing test and then gives every test that killed nothing a run of its own.  The unmutated suite must be green (it is run before
landing; the script does not repeat it).

    python tools/mutate_dbn.py -o docs/mutation.md            # all mutants
    python tools/mutate_dbn.py --only M08 M09                  # a few

A mutant whose ``old`` text is not found exactly once is an error (the list is kept in step
with the code).  Nothing outside the scratch directory is modified.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable

T = "tests/dbn/test_"


@dataclass(frozen=True)
class Mutant:
    key: str
    path: str  # relative to src/talkface
    old: str
    new: str
    what: str
    tests: tuple[str, ...]  # test files (relative to the repository) run against it


def _m(key, path, old, new, what, *tests):
    """``tests``: ``name`` (tests/dbn/test_<name>.py) or ``name::test_function``."""
    return Mutant(key, path, old, new, what, tuple(f"{T}{t.replace('::', '.py::', 1)}"
                                                   if "::" in t else f"{T}{t}.py" for t in tests))


TR = "training::"
MUTANTS = [
    # --- emissions ------------------------------------------------------------------------
    _m("M01", "dbn/emissions.py", "D * _LOG_2PI + np.log(variances.reshape(-1, D)).sum(axis=1)",
       "D * _LOG_2PI + 0.5 * np.log(variances.reshape(-1, D)).sum(axis=1)", "Gaussian log-normaliser wrong",
       "emissions", "hmmlearn::test_sentence_model_matches_dense_hmmlearn"),
    _m("M02", "dbn/emissions.py", "    var = np.maximum(var, floor[None, :])\n", "",
       "variance floor dropped", "emissions"),
    # --- topology -------------------------------------------------------------------------
    _m("M03", "dbn/topology.py", "if abs(a - v) <= self.max_async", "if abs(a - v) < self.max_async + (a == 0)",
       "band of joint states wrong", "topology", "mstep::test_topologies_cover_every_row_type"),
    _m("M04", "dbn/topology.py", "            if k == self.exit_state:\n                arcs.append((k, K))",
       "            if k >= self.exit_state - 1:\n                arcs.append((k, K))",
       "exit arc also from the last-but-one joint state", "topology",
       "mstep::test_topologies_cover_every_row_type"),
    _m("M05", "dbn/topology.py", "        if self.max_async < abs(self.n_audio - self.n_visual):",
       "        if False:", "unreachable exit not rejected", "topology", "failures::test_bad_config"),
    _m("M06", "dbn/kernels.py",
       "            audio_col[s] = r * n_audio + ia",
       "            audio_col[s] = min(l, n_unique - 1) * n_audio + ia",
       "repeated phones get their own emission columns", "topology"),
    _m("M07", "dbn/topology.py", "        return max(self.n_audio, self.n_visual)",
       "        return min(self.n_audio, self.n_visual)", "minimum duration wrong", "topology"),
    # --- transitions (models.py) ----------------------------------------------------------
    _m("M08", "dbn/models.py", "        r = np.sqrt(g[_BOTH] / g[_STAY]) if g[_STAY] > 0 else np.inf",
       "        r = (g[_BOTH] / g[_STAY]) if g[_STAY] > 0 else np.inf",
       "{00,11} rows: r without the square root (p_a, p_v no longer give the row)", "mstep",
       TR + "test_recovers_the_exit_probabilities_of_sampled_data"),
    _m("M09", "dbn/models.py", "            return q, ratio(g[_BOTH], g[_V]), ratio(g[_V], g[_STAY])",
       "            return q, ratio(g[_BOTH], g[_STAY]), ratio(g[_V], g[_STAY])",
       "{00,01,11} rows: p_a from the wrong ratio", "mstep"),
    _m("M10", "dbn/models.py", "        pa = (counts[ix[_A]] + counts[ix[_BOTH]]) / n",
       "        pa = counts[ix[_A]] / n", "four-arc rows: audio marginal misses c11", "mstep",
       TR + "test_chmm_training_mstep_is_the_row_optimum"),
    _m("M11", "dbn/models.py", "        step = np.linalg.pinv(n * cov, rcond=1e-12) @ grad",
       "        step = np.linalg.pinv(n * cov, rcond=1e-12) @ grad * 1e-3",
       "Newton fallback: a tiny step (stops far from the optimum)", "mstep"),
    _m("M12", "dbn/models.py",
       "        if floor > 0 and q.min() < floor:\n            pa, pv = _floored_factored_row(codes, counts, floor, (pa, pv))\n"
       "            q = loglinear_row_probs(codes, pa, pv)\n        return q, float(pa), float(pv)",
       "        return q, float(pa), float(pv)", "four-arc rows ignore the floor", "mstep"),
    _m("M13", "dbn/models.py", "            if total[p, j] <= 0:\n                continue\n",
       "            if total[p, j] <= 0:\n                arc_p[p, sel] = 1.0 / sel.sum()\n"
       "                continue\n", "unvisited rows reset to uniform instead of kept", "mstep"),
    _m("M14", "dbn/models.py", "    pa = np.where(total > 0, adv_a / np.where(total > 0, total, 1.0), np.nan)",
       "    pa = np.where(total > 0, 0.5, np.nan)", "chain_step_probs returns 1/2 "
       "(the mutation test_chmm_transitions_factorise_after_every_mstep survived)",
       "transitions", "mstep::test_own_expected_counts_return_the_chmm"),
    _m("M15", "dbn/models.py", "    out = raw / Z[:, src]\n", "    out = raw\n",
       "factored rows not renormalised", "transitions"),
    _m("M16", "dbn/models.py", "    if floor > 0:\n        out = floor_rows(topology, out, floor)\n",
       "    if floor > 0:\n        out = np.clip(out, floor, None)\n",
       "factored floor by clipping (rows no longer sum to one)", "transitions"),
    _m("M17", "dbn/models.py", "        p = np.where(fixed, floor, free_mass[groups] * share)",
       "        p = np.where(fixed, floor, share)", "floored_normalise forgets the floored mass",
       "transitions"),
    _m("M18", "dbn/models.py",
       "    groups = (np.arange(P)[:, None] * K + src[None, :]).reshape(-1)\n    return floored_normalise(counts.reshape(-1), groups, P * K, floor).reshape(P, n)",
       "    groups = np.broadcast_to(src[None, :], (P, n)).reshape(-1)\n    return floored_normalise(counts.reshape(-1), groups, K, floor).reshape(P, n)",
       "free rows normalised across phones", "transitions", "hmmlearn"),
    _m("M19", "dbn/models.py",
       "    return np.atleast_2d(chain_a)[:, st[:, 0]], np.atleast_2d(chain_v)[:, st[:, 1]]",
       "    return np.atleast_2d(chain_a)[:, st[:, 0]], np.atleast_2d(chain_v)[:, st[:, 0]]",
       "I-HMM: visual chain indexed by the audio state", "transitions"),
    # --- PhoneDBNSet ----------------------------------------------------------------------
    _m("M20", "dbn/models.py", "        if stamp != self._arcs_stamp:", "        if False:",
       "sentence_arrays cache never invalidated", "io"),
    _m("M21", "dbn/models.py",
       "        if not np.isfinite(lp):\n            raise DataError(None, \"the utterance has probability zero under its sentence model\")\n        return self._result(sen, path, lp, phones)",
       "        return self._result(sen, path, lp, phones)", "decode_causal returns -inf silently",
       "failures"),
    _m("M22", "dbn/models.py", "        unknown = sorted({p for p in phones if p not in self._index})",
       "        unknown = sorted({p for p in phones if p not in self._index})[:1]",
       "only the first unknown phone listed", "failures"),
    _m("M23", "dbn/models.py", "    if not augment_checked(X, out):", "    if False:",
       "NaN input accepted", "failures"),
    _m("M24", "dbn/models.py", "        if T < sen.min_duration:", "        if T < sen.min_duration - 1:",
       "too-short utterances not rejected", "failures"),
    _m("M25", "dbn/models.py", "        if not 0.0 < self.var_floor < 1.0:", "        if not 0.0 <= self.var_floor < 1.0:",
       "var_floor = 0 accepted", "failures"),
    _m("M26", "dbn/models.py", "        ends = np.concatenate([cuts, [pi.size]])",
       "        ends = np.concatenate([cuts - 1, [pi.size]])", "segments end one frame early",
       "failures"),
    _m("M27", "dbn/models.py", "        return self.means_v[ids[result.phone_index], result.visual_state]",
       "        return self.means_v[ids[result.phone_index], result.audio_state]",
       "visual mean path follows the audio state", "failures"),
    _m("M28", "dbn/models.py",
       "            la, lv = self._emission_tables(sen, audio, visual, ws, key)",
       "            la, lv = self._emission_tables(sen, audio, None, ws, key)",
       "decode ignores the visual stream", "oracle::test_model_methods_match_enumeration"),
    _m("M29", "dbn/models.py", "_ARRAYS = (\"means_a\", \"vars_a\", \"means_v\", \"vars_v\", \"arc_p\", \"step_a\", \"step_v\",",
       "_ARRAYS = (\"means_a\", \"vars_a\", \"means_v\", \"vars_v\", \"arc_p\", \"step_a\", \"step_a\",",
       "step_v saved as step_a", "io"),
    _m("M30", "dbn/models.py", "    arrays, meta = load_artifact(path, kind=MODEL_KIND, versions=FORMAT_VERSION)",
       "    arrays, meta = load_artifact(path, kind=MODEL_KIND, versions=(FORMAT_VERSION, 2))",
       "a future format version accepted", "io"),
    _m("M31", "io.py", "    if _digest(arrays, meta) != header.get(\"sha256\"):", "    if False:",
       "artefact checksum not verified", "io"),
    # --- decoding -------------------------------------------------------------------------
    _m("M32", "dbn/decoding.py", "            sa, ws, la, lv, check=check,", "            sa, ws, la, lv, check=False,",
       "scaled answer never checked", "stability"),
    _m("M33", "dbn/decoding.py", "            float(ma.sum() + mv.sum()))", "            0.0)",
       "log-domain fallback forgets the per-frame shifts", "stability"),
    _m("M34", "dbn/kernels.py",
       "            if m == self_loops and s == S - 1:", "            if m == self_loops and s == S:",
       "free end: last state not absorbing", "hmmlearn"),
    _m("M35", "dbn/decoding.py", "    return alpha.argmax(axis=1).astype(np.int64), lp",
       "    return alpha.argmax(axis=1).astype(np.int64), lp + 1.0",
       "causal decoder's log p off by one nat", "oracle"),
    # --- kernels --------------------------------------------------------------------------
    _m("M36", "dbn/kernels.py", "                pre[s] = dia_p[0, s] * alpha[ut1, s]\n",
       "                pre[s] = 0.5 * dia_p[0, s] * alpha[ut1, s]\n", "forward: self loops halved",
       "hmmlearn", "oracle"),
    _m("M37", "dbn/kernels.py",
       "            counts[final_arc] += 1.0  # every utterance leaves by its final exit",
       "            counts[final_arc] += 0.0", "scaled E-step: final exit not counted",
       "oracle"),
    _m("M38", "dbn/kernels.py", "        if t > 0:\n            s = s - offsets[bp[t, s]]\n    return top",
       "        if t > 0:\n            s = s - offsets[max(bp[t, s] - 1, 0)]\n    return top",
       "Viterbi back-tracking off the path", "oracle"),
    _m("M39", "dbn/kernels.py", "            g = math.exp(lalpha[t, s] + lbeta[s] - lp)",
       "            g = math.exp(lalpha[t, s] + lbeta[s] - lp) * (1.0 + 1e-6 * t)",
       "log-domain posteriors drift", "stability"),
    _m("M40", "dbn/kernels.py", "        for t in range(T):\n            path[t] = -1\n        return -np.inf",
       "        return -np.inf", "impossible Viterbi leaves the path unset",
       "stability::test_impossible_utterance_is_reported_not_nan"),
    # --- the fused scaled kernel (scaled_fb: checks, beta support, moments) ----------------
    _m("M74", "dbn/kernels.py", "                n_ev += 1\n", "",
       "scaled kernel: drop events not recorded (the dropped-mass check sees nothing)", "stability", "estep"),
    _m("M75", "dbn/kernels.py", "        nxt[j] = eta[j] + la[ut, acol[j]] + lv[ut, vcol[j]]", "        nxt[j] = eta[j]",
       "dropped-mass bounds: the emission-only suffix recursion (both bounds use it) leaves out the emissions", "stability", "estep"),
    _m("M85", "dbn/kernels.py", "        g += _row_max(la, t) + _row_max(lv, t)", "        g += 0.0",
       "dropped-mass bound: the coarse suffix bound leaves out the emissions", "stability", "estep"),
    _m("M86", "dbn/kernels.py", "            total += math.exp(e)\n            shadow[j] = -np.inf", "            shadow[j] = -np.inf",
       "shadow bound: what leaves the shadow is not charged", "stability", "estep"),
    _m("M87", "dbn/kernels.py", "                nxt[j] = mx + math.log(acc) + la[t, acol[j]] + lv[t, vcol[j]]", "                nxt[j] = mx + math.log(acc)",
       "shadow bound: the shadow's recursion leaves out the emissions", "stability", "estep"),
    _m("M88", "dbn/kernels.py", "            v = _event_log(ev_share[i]) + a_t[t]", "            v = _event_log(ev_share[i])",
       "shadow bound: drop events enter the shadow in the frame's scale, not absolute", "stability", "estep"),
    _m("M89", "dbn/kernels.py", "            seg[last - i0] = ck[t // K]", "            seg[last - i0] = ck[n_seg - 1]",
       "shadow bound: every segment's suffix bounds start from the last frame's", "stability", "estep"),
    _m("M90", "dbn/kernels.py", "_POSTERIOR_DROP_TOTAL = 1e-16", "_POSTERIOR_DROP_TOTAL = 1e-6",
       "backward: dropped paths may weigh 1e-6 of p(O) (what they weigh shows)", "oracle", "stability"),
    _m("M91", "dbn/kernels.py", "        p = p * r + 1.0 / 479001600.0\n", "        p = p * r + 0.0\n",
       "forward's exp: the Taylor polynomial one degree short", "kernels", "oracle", "stability", "hmmlearn"),
    _m("M92", "dbn/kernels.py", "        r = r - kf * _LN2_LO\n", "",
       "forward's exp: ln 2 in one part (range reduction off by 1e-10 per unit of k)", "kernels", "oracle", "hmmlearn"),
    _m("M93", "dbn/kernels.py", "        return math.exp(l_all) + n_log * math.exp(top)", "        return 0.0",
       "dropped-mass bound: the all-events-at-once bound charges nothing", "stability"),
    _m("M94", "dbn/kernels.py", "                lin += x\n            else:\n                top = max(top, x + base)",
       "                lin += 0.0\n            else:\n                top = max(top, x + base)",
       "dropped-mass bound: the all-events-at-once bound leaves out the linear shares", "stability"),
    _m("M95", "dbn/kernels.py", "                    ev_share[n_ev] = xl * inv * _SHARE_ROUNDING",
       "                    ev_share[n_ev] = xl * _SHARE_ROUNDING",
       "drop events: the linear share not divided by the frame's normaliser", "stability"),
    _m("M96", "dbn/kernels.py", "        hi_v = max(hi_v, vpos[s])", "        hi_v = vpos[s]",
       "forward: the window's range of visual positions ends at its last state's (not the largest)", "kernels", "oracle", "stability", "hmmlearn"),
    _m("M97", "dbn/kernels.py", "            if m == self_loops and s == S - 1:", "            if m == self_loops and s == S - 2:",
       "sentence arrays: the free end's absorbing self loop on the wrong state", "topology", "hmmlearn"),
    _m("M76", "dbn/kernels.py", "        j0 = max(plo, glo - dmax)", "        j0 = max(plo, glo - dmax + 1)",
       "backward: beta support misses the predecessors at the largest offset", "oracle", "estep",
       "stability::test_the_backward_pass_keeps_the_predecessor_on_the_widest_diagonal"),
    _m("M77", "dbn/kernels.py", "                sum_a[k] += o\n", "                sum_a[k] += o * o\n",
       "E-step: audio occupancy sums squared posteriors", "estep", TR + "test_em_never_lowers_the_training_likelihood"),
    _m("M78", "dbn/kernels.py", "                o = ov[k]\n                if o == 0.0:\n                    continue\n                ov[k] = 0.0\n", "                ov[k] = 0.0\n                o = ov[k]\n                if o == 0.0:\n                    continue\n",
       "E-step: visual moments read the posterior after clearing it", "estep", TR + "test_em_never_lowers_the_training_likelihood"),
    _m("M79", "dbn/kernels.py", "        sh = ma + mv", "        sh = ma",
       "scaled forward: the visual shift left out of log p", "oracle", "estep"),
    _m("M80", "dbn/kernels.py", "            sx_g[g, d] += mom[k, D + d]", "            sx_g[g, d] += mom[k, d]",
       "E-step: first moments added to the chunk totals from the second-moment columns", "estep"),
    _m("M81", "dbn/kernels.py", "        for k in range(counts.size):\n            arc_counts[k] += counts[k]\n", "",
       "E-step: the utterance's arc counts never added to the chunk totals", "estep"),
    _m("M82", "dbn/kernels.py", "    D = mom.shape[1] // 2\n    if D == 0:\n        return\n", "    D = mom.shape[1] // 2\n",
       "E-step: a stream without moments (weight 0) still adds occupancies", "estep"),
    # --- training -------------------------------------------------------------------------
    _m("M41", "dbn/training.py", "        return self.fixed.setdefault(name, mask)", "        return mask",
       "back-off sets decided anew every M-step", TR + "test_em_never_lowers_the_training_likelihood"),
    _m("M42", "dbn/emissions.py", "    var = np.where(unvisited[:, None], prev_vars, var)\n",
       "    var = np.where(unvisited[:, None], prev_vars, var) * 1.05\n",
       "variance M-step inflated by 5 % (not the maximiser)",
       TR + "test_em_never_lowers_the_training_likelihood"),
    _m("M43", "dbn/training.py", "        if uniform:\n            params.arc_p = coupled\n            return\n", "",
       "P-HMM uniform pass: free rows (asynchronous arcs at the floor)",
       TR + "test_phmm_asynchronous_arcs_start_like_the_chmm_ones"),
    _m("M44", "dbn/training.py",
       "        params.arc_p, params.step_a, params.step_v, _ = chmm_transition_mstep(\n"
       "            params.topology, counts, ctx.config.trans_floor, params.arc_p, params.step_a,\n"
       "            params.step_v)",
       "        from talkface.dbn.models import chain_step_probs\n"
       "        pa, pv, tot = chain_step_probs(params.topology, counts)\n"
       "        params.step_a = np.where(tot > 0, pa, params.step_a)\n"
       "        params.step_v = np.where(tot > 0, pv, params.step_v)\n"
       "        params.arc_p = factored_arc_probs(params.topology, params.step_a, params.step_v,\n"
       "                                          ctx.config.trans_floor)",
       "C-HMM: the old marginal M-step", TR + "test_chmm_training_mstep_is_the_row_optimum",
       TR + "test_recovers_the_exit_probabilities_of_sampled_data",
       TR + "test_recovers_a_chmm_with_a_visual_lead"),
    _m("M45", "dbn/training.py", "        params.arc_p = np.where((tied & visited)[:, src], coupled, new)",
       "        params.arc_p = new", "P-HMM: rarely visited rows not tied",
       "mstep::test_phmm_tied_rows_are_the_exact_chmm_estimate"),
    _m("M46", "dbn/training.py",
       "        step_a, step_v = kron_step_probs(topo, pa_chain, pv_chain)",
       "        step_a, step_v = kron_step_probs(topo, pv_chain, pa_chain)",
       "I-HMM assembled with the chains swapped",
       TR + "test_ihmm_transitions_are_the_restricted_kronecker_product"),
    _m("M47", "dbn/training.py", "            ctx.record(\"setup\", index[p], \"no-tokens\", ", "            (lambda *a: None)(\"setup\", index[p], \"no-tokens\", ",
       "phone without tokens not recorded", TR + "test_few_token_phone_backs_off_without_nan"),
    _m("M48", "dbn/training.py", "            work = [[(it[0], *it[4], it[3]) for it in ch] for ch in chunks]",
       "            work = [[(it[0], *it[4], it[3]) for it in ch] for ch in chunks[:-1]]",
       "parallel E-step drops a chunk", TR + "test_parallel_and_plugged_executors_match_serial"),
    _m("M49", "dbn/training.py", "            if s != pos or e <= s:", "            if e <= s:",
       "gaps between segments accepted", TR + "test_fit_rejects_inconsistent_input"),
    _m("M50", "dbn/training.py", "    iv = np.clip(iv, ia - topo.max_async, ia + topo.max_async)",
       "    iv = np.clip(ia, ia - topo.max_async, ia + topo.max_async)",
       "uniform split: visual chain copies the audio chain (no effect on two equal chains; it collapses the I-HMM's one-chain visual model)",
       TR + "test_em_never_lowers_the_training_likelihood"),
    # --- recognition ----------------------------------------------------------------------
    _m("M51", "dbn/recognition.py", "        back_state[t, entered, 0] = -1\n", "",
       "recogniser forgets where phones were entered", "recognition"),
    _m("M52", "dbn/recognition.py", "        rows = c[:n] / c[:n].sum(axis=1, keepdims=True)",
       "        rows = c[:n] / c[:n].sum()", "bigram rows not normalised", "recognition"),
    _m("M53", "dbn/recognition.py", "            cur[j] = min(prev[j] + 1, cur[j - 1] + 1, prev[j - 1] + (r != h))",
       "            cur[j] = min(prev[j] + 1, cur[j - 1] + 1, prev[j - 1] + 2 * (r != h))",
       "edit distance: substitutions cost 2", "recognition"),
    _m("M54", "dbn/recognition.py", "        raise ParameterError(f\"audio: expected shape (T>0, {Da}), got {audio.shape}\")",
       "        pass", "recogniser accepts bad audio", "recognition"),
    _m("M55", "dbn/recognition.py", "        back_phone[t] = enter.argmax(axis=0)",
       "        back_phone[t] = enter.argmin(axis=0)", "recogniser back-tracks to the worst phone",
       "recognition"),
    # --- added for the tests that had no kill (docs/mutation.md) ---------------------------
    _m("M56", "dbn/training.py",
       "                       \"(C-HMM) estimate\", detail={\"visits\": float(total[p, k])})",
       "                       f\"(C-HMM) estimate ({float(total[p, k]):.3f} visits)\", detail={})",
       "tied-row record keyed by its visits (one record per EM iteration)", "backoff_records"),
    _m("M57", "dbn/models.py", "    weights = counts / counts.sum()", "    weights = counts",
       "floored four-arc rows solved on raw counts (SLSQP stops at its start)", "mstep_extremes"),
    _m("M58", "dbn/recognition.py",
       "    start, nxt, end = lm_weight * start, lm_weight * nxt + insertion_penalty, lm_weight * end",
       "    start, nxt, end = start, nxt + insertion_penalty, end",
       "recogniser ignores the language-model weight",
       "recognition::test_recogniser_finds_the_best_sequence_and_segmentation"),
    _m("M59", "dbn/models.py", "            visual_state=v_of.take(path), log_prob=lp, phones=tuple(phones),",
       "            visual_state=a_of.take(path), log_prob=lp, phones=tuple(phones),",
       "decoded visual state is the audio state", TR + "test_recovers_a_chmm_with_a_visual_lead"),
    _m("M60", "dbn/models.py", "    return z - (top + np.log(np.exp(z - top).sum()))",
       "    q = np.exp(z - top)\n    return np.log(q / q.sum())",
       "row log-probabilities taken in the probability domain", "row_logdomain"),
    _m("M61", "dbn/models.py", "    z = (codes >> 1) * theta[0] + (codes & 1) * theta[1]",
       "    z = (codes & 1) * theta[0] + (codes >> 1) * theta[1]",
       "row natural parameters swapped between the chains", "row_logdomain"),
    # --- test-time fMLLR (dbn/adaptation.py) ---------------------------------------------
    _m("M62", "dbn/adaptation.py", "return float(stats.beta * logdet +",
       "return float(-stats.beta * logdet +", "fMLLR: log-det term of Q with the wrong sign",
       "adaptation"),
    _m("M63", "dbn/adaptation.py", "disc = np.sqrt(eps2 * eps2 + 4.0 * eps1 * stats.beta)",
       "disc = np.sqrt(abs(eps2 * eps2 - 4.0 * eps1 * stats.beta))",
       "fMLLR: log-det term of the row quadratic with the wrong sign", "adaptation"),
    _m("M64", "dbn/adaptation.py", "p[:D] = np.linalg.solve(A, e)",
       "p[:D] = np.linalg.solve(A.T, e)", "fMLLR: cofactors of a column, not of the row",
       "adaptation"),
    _m("M65", "dbn/adaptation.py", "u = alpha * Gi_p + Gi_h", "u = alpha * Gi_p - Gi_h",
       "fMLLR: row update with k's sign flipped", "adaptation"),
    _m("M66", "dbn/adaptation.py", "u = candidates[int(np.argmax(values))]",
       "u = candidates[int(np.argmin(values))]", "fMLLR: the worse root of the quadratic",
       "adaptation"),
    _m("M67", "dbn/adaptation.py", "omega = gamma @ prec ", "omega = gamma @ variances ",
       "fMLLR: G weighted by variances, not precisions", "adaptation"),
    _m("M68", "dbn/adaptation.py", "E[:, idx, idx] += variances", "E[:, idx, idx] += 0.0",
       "fMLLR: prior statistics without the Gaussians' covariance", "adaptation"),
    _m("M69", "dbn/adaptation.py", "stats = fmllr_stats(X, gamma,",
       "stats = fmllr_stats(features, gamma,",
       "fMLLR: later passes accumulate the transformed features", "adaptation"),
    _m("M70", "dbn/adaptation.py", "ll_new = ll_y + T * float", "ll_new = ll_y + 0 * float",
       "fMLLR: pass likelihood without the Jacobian", "adaptation"),
    _m("M71", "dbn/adaptation.py", "        w_fix[i] = 1.0\n", "        w_fix[i] = 0.0\n",
       "fMLLR: bias-only family drops A = I", "adaptation"),
    _m("M72", "dbn/adaptation.py", "        if frames >= self.min_frames_full:",
       "        if frames > self.min_frames_full:", "fMLLR: full-transform threshold off by one",
       "adaptation"),
    _m("M73", "dbn/adaptation.py", "    mode = config.mode_for(T)\n",
       "    mode = 'full' if T > 1 else config.mode_for(T)\n",
       "fMLLR: the full transform whatever the occupancy", "adaptation"),
    # --- the compiled per-item E-step (eighth session) -------------------------------------
    _m("M98", "dbn/kernels.py",
       "            dia_arc[entry, l * K] = phone_ids[l - 1] * n_arcs + exit_arc",
       "            dia_arc[entry, l * K] = phone_ids[l] * n_arcs + exit_arc",
       "sentence tiling: a phone is entered by its own exit arc, not the previous phone's",
       "topology", "estep"),
    _m("M99", "dbn/kernels.py", "            lp = log_flat[k] if k >= 0 else -np.inf",
       "            lp = log_flat[k - 1] if k >= 1 else -np.inf",
       "sentence arrays: arc logs read one entry off", "topology", "stability"),
    _m("M100", "dbn/kernels.py", "    if weight != 1.0:\n        table *= weight",
       "    if weight == 1.0:\n        table *= weight",
       "tables: the stream weight never applied", "estep", "training"),
    _m("M101", "dbn/kernels.py", "        True, True, False, False, True)",
       "        False, True, False, False, True)",
       "training E-step: the scaled kernel's checks switched off", "estep", "stability"),
    _m("M102", "dbn/kernels.py", "        acc += x\n", "        acc = x\n",
       "checks: a frame's kept mass A_t without the earlier frames", "stability", "estep"),
    _m("M103", "dbn/training.py", "        if status == kernels.OK:\n            st.log_prob += lp",
       "        if status != kernels.NOT_FINITE:\n            st.log_prob += lp",
       "training E-step: an item the kernel refused counted without its log-domain statistics",
       "estep", "stability"),
    _m("M104", "dbn/kernels.py",
       "            if check and not keep and (pre[us] != 0.0 or not exact_products):",
       "            if check and not keep and (pre[us] != 0.0):",
       "checks: unreached states skipped even where an arc times a share can underflow",
       "stability::test_drop_events_are_the_dropped_states_that_can_carry_mass", "stability"),
    _m("M105", "dbn/kernels.py",
       "            if check and not keep and (pre[us] != 0.0 or not exact_products):",
       "            if check and not keep:",
       "checks: unreached states (no mass) recorded as events (slower, not wrong)",
       "stability::test_drop_events_are_the_dropped_states_that_can_carry_mass"),
    _m("M106", "dbn/kernels.py", "                if p != 0.0 and not p >= _EXACT_ARC_MIN:",
       "                if p != 0.0 and not p >= 1e-200:",
       "checks: arcs far above the underflow limit taken for ones that can underflow",
       "stability::test_drop_events_are_the_dropped_states_that_can_carry_mass"),
    _m("M107", "dbn/kernels.py",
       "                    if e > _MAX_EXP:\n", "                    if e > 1e300:\n",
       "recomputed frame: an emission factor beyond e^700 not sent to the log domain",
       "stability::test_a_frame_recomputed_around_a_tiny_pre_is_not_understated"),
    _m("M108", "dbn/kernels.py", "_TINY = _NORMAL_MIN / _FORWARD_DROP", "_TINY = 1e-200",
       "forward: a frame kept unrecomputed down to a normaliser of 1e-200 (subnormal shares)",
       "stability::test_a_kept_share_has_all_its_bits"),
    _m("M109", "dbn/kernels.py", "            eta[i] = x if x > e else e\n", "            eta[i] = e\n",
       "checks' suffix bound: only the self loop's successor counted",
       "stability::test_the_dropped_mass_bound_is_an_upper_bound", "stability"),
]


def _apply(root: Path, m: Mutant) -> tuple[Path, str]:
    path = root / "talkface" / m.path
    text = path.read_text()
    n = text.count(m.old)
    if n != 1:
        raise SystemExit(f"{m.key}: the text to mutate occurs {n} times in {m.path}")
    path.write_text(text.replace(m.old, m.new))
    return path, text


def _run(src: Path, tests: tuple[str, ...], xml: Path, timeout: float,
         first_failure: bool) -> tuple[set, set, str]:
    env = dict(os.environ, PYTHONPATH=str(src), PYTHONDONTWRITEBYTECODE="1")
    cmd = [PY, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-W", "ignore",
           f"--junitxml={xml}", *(["-x"] if first_failure else []), *tests]
    try:
        proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True,
                              timeout=timeout)
        status = "ran"
    except subprocess.TimeoutExpired:
        return set(), set(), "timeout"
    failed, passed = set(), set()
    if xml.exists():
        for case in ET.parse(xml).getroot().iter("testcase"):
            name = f"{case.get('classname', '').split('.')[-1]}::{case.get('name').split('[')[0]}"
            if case.find("failure") is not None or case.find("error") is not None:
                failed.add(name)
            elif case.find("skipped") is None:
                passed.add(name)
        xml.unlink()
    if proc.returncode not in (0, 1):
        status = f"pytest exit {proc.returncode}"
    return failed, passed - failed, status


def _collect(src: Path, files: list[str]) -> dict[str, list[str]]:
    """Test functions per file (``module::function``), by pytest's own collection."""
    env = dict(os.environ, PYTHONPATH=str(src))
    out = subprocess.run([PY, "-m", "pytest", "-q", "--collect-only", "-p", "no:cacheprovider",
                          *files], cwd=ROOT, env=env, capture_output=True, text=True).stdout
    tests: dict[str, list[str]] = {f: [] for f in files}
    for line in out.splitlines():
        if "::" in line:
            path, name = line.split("::", 1)
            key = f"{Path(path).stem}::{name.split('[')[0]}"
            if path in tests and key not in tests[path]:
                tests[path].append(key)
    return tests


class _Scratch:
    """The scratch copy of src/ with one mutant applied at a time."""

    def __init__(self, src: Path) -> None:
        self.src = src

    def run(self, m: Mutant, tests: tuple[str, ...], xml: Path, timeout: float,
            first_failure: bool) -> tuple[set, str]:
        path, original = _apply(self.src, m)
        stat = path.stat()
        try:
            killed, _, status = _run(self.src, tests, xml, timeout, first_failure)
        finally:
            path.write_text(original)
            os.utime(path, ns=(stat.st_atime_ns, stat.st_mtime_ns))
        return ({"(timeout)"} if status == "timeout" else killed), status


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("-o", "--output", type=Path, default=None, help="Markdown report")
    ap.add_argument("--only", nargs="*", default=None, help="mutant keys")
    ap.add_argument("--timeout", type=float, default=900.0, help="seconds per pytest run")
    ap.add_argument("--first-failure", action="store_true",
                    help="stop each run at its first failing test (-x), then give each test "
                    "that killed nothing a run of its own against its file's mutants")
    args = ap.parse_args(argv)
    chosen = [m for m in MUTANTS if args.only is None or m.key in args.only]
    files = sorted({t.split("::")[0] for m in chosen for t in m.tests})
    kills: dict[str, set[str]] = {}
    rows: dict[str, set[str]] = {}
    with tempfile.TemporaryDirectory(prefix="talkface-mutants-") as tmp:
        src = Path(tmp) / "src"
        shutil.copytree(ROOT / "src", src, copy_function=shutil.copy2,
                        ignore=shutil.ignore_patterns("__pycache__", "*.egg-info"))
        scratch = _Scratch(src)
        tests_of = _collect(src, files)
        for ts in tests_of.values():
            for t in ts:
                kills[t] = set()
        xml = Path(tmp) / "run.xml"
        for m in chosen:
            t1 = time.time()
            killed, _ = scratch.run(m, m.tests, xml, args.timeout, args.first_failure)
            rows[m.key] = set(killed)
            for t in killed:
                kills.setdefault(t, set()).add(m.key)
            print(f"{m.key} {m.what}: {', '.join(sorted(killed)) or 'SURVIVED'}"
                  f" ({time.time() - t1:.0f} s)", flush=True)
        if args.first_failure:
            # Second pass: each test that killed nothing, alone, against its file's mutants.
            for f, ts in tests_of.items():
                for t in ts:
                    if kills[t]:
                        continue
                    for m in chosen:
                        if f not in {x.split("::")[0] for x in m.tests}:
                            continue
                        killed, _ = scratch.run(m, (f"{f}::{t.split('::')[1]}",), xml,
                                                args.timeout, True)
                        if killed:
                            kills[t].add(m.key)
                            rows[m.key] |= killed
                            print(f"{t}: killed {m.key}", flush=True)
                            break
                    else:
                        print(f"{t}: killed none of its file's mutants", flush=True)
    lines = ["| mutant | module | what | killed by |", "|---|---|---|---|"]
    for m in chosen:
        killed = sorted(rows[m.key])
        who = ", ".join(f"`{k}`" for k in killed) if killed else "**survived**"
        lines.append(f"| {m.key} | {m.path} | {m.what} | {who} |")
    lines += ["", "| test | mutants it killed |", "|---|---|"]
    for t in sorted(kills):
        ms = sorted(kills[t])
        lines.append(f"| `{t}` | {', '.join(ms) if ms else '**none**'} |")
    report = "\n".join(lines) + "\n"
    survivors = [m.key for m in chosen if not rows[m.key]]
    idle = [t for t in sorted(kills) if not kills[t]]
    print(f"{len(chosen) - len(survivors)} of {len(chosen)} mutants killed; survivors: "
          f"{survivors}; tests that killed none: {idle}")
    if args.output:
        args.output.write_text(report)
    else:
        print(report)
    return 0


if __name__ == "__main__":
    sys.exit(main())
