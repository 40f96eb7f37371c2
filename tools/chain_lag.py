"""Inter-chain lags a trained C-HMM decodes, against the generator's true lip lead.

For every phone token of the chosen utterances and every chain-state boundary ``i`` of it
(``i = 1 .. N - 1``), the lag is ``t_a(i) - t_v(i)``: the frame the audio chain enters state
``i`` minus the frame the visual chain does (positive: the visual chain is ahead), in ms at the
120 Hz frame rate.  Reported over all boundaries and over those of the phone before each
bilabial (/p b m/), where the generator's lip lead lives; the truth (``truth/<id>.json``,
``bilabial_leads_s``: label start minus the visible closing onset) gives the true lead.  The
decoders: full audio + visual Viterbi (what the model learned) and audio-only Viterbi (what
synthesis uses).

    python tools/chain_lag.py data/models/chmm-3x3-a1 data/vtl-de [--ids utt0313 ...]

Default utterances: the model's held-out ones (``meta["held_out"]``).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from talkface.corpus.layout import load_corpus
from talkface.features.pipeline import corpus_features
from talkface.model import TalkingFaceModel, visual_stream

FRAME_MS = 1000.0 / 120.0
BILABIALS = {"p", "b", "m"}


def boundary_lags(dec, n_states: int) -> list[tuple[int, list[float]]]:
    """Per phone position, the lags (frames) of its chain-state boundaries."""
    out = []
    pos = dec.phone_index
    for l in np.unique(pos):
        idx = np.flatnonzero(pos == l)
        a, v = dec.audio_state[idx], dec.visual_state[idx]
        lags = []
        for i in range(1, n_states):
            ta, tv = np.flatnonzero(a >= i), np.flatnonzero(v >= i)
            if ta.size and tv.size:
                lags.append(float(ta[0] - tv[0]))
        out.append((int(l), lags))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model")
    ap.add_argument("corpus")
    ap.add_argument("--ids", nargs="*", default=None)
    ap.add_argument("--all", action="store_true", help="every utterance of the corpus")
    args = ap.parse_args(argv)
    model = TalkingFaceModel.load(args.model)
    corpus = load_corpus(args.corpus)
    ids = (None if args.all else args.ids or model.meta.get("held_out"))
    feats, failures, _ = corpus_features(corpus, ids=ids)
    n = model.dbn.topology.n_audio
    stats = {"av": {"all": [], "pre_bilabial": []}, "audio": {"all": [], "pre_bilabial": []}}
    true_leads = []
    for uid, f in sorted(feats.items()):
        phones = [p for p, _, _ in f.segments]
        vis = visual_stream(model.transform.transform(f.lsp, f.vdisp), model.visual_deltas)
        decs = {"av": model.dbn.decode(f.lpcc, phones, vis),
                "audio": model.dbn.decode_audio_only(f.lpcc, phones)}
        for name, dec in decs.items():
            for l, lags in boundary_lags(dec, n):
                stats[name]["all"].extend(lags)
                if l + 1 < len(phones) and phones[l + 1] in BILABIALS:
                    stats[name]["pre_bilabial"].extend(lags)
        truth = Path(args.corpus) / "truth" / f"{uid}.json"
        if truth.exists():
            true_leads.extend(json.loads(truth.read_text()).get("bilabial_leads_s", []))
    res = {"utterances": len(feats), "true_bilabial_lead_ms": {
        "n": len(true_leads), "median": float(np.median(true_leads) * 1000) if true_leads
        else None}}
    for name, d in stats.items():
        for k, v in d.items():
            v = np.asarray(v) * FRAME_MS
            res[f"{name}/{k}"] = {"n": int(v.size), "median_ms": float(np.median(v)),
                                  "mean_ms": float(v.mean()),
                                  "share_visual_ahead": float((v > 0).mean()),
                                  "share_audio_ahead": float((v < 0).mean())}
    print(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
