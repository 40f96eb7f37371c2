#!/usr/bin/env python3
"""Facts about a generated corpus, from its truth/<id>.json files: durations, phone coverage,
timing edits and the measured lip lead before bilabial closures.

    python tools/vtl_corpus/report.py data/vtl-de
"""

from __future__ import annotations

import json
import sys
from collections import Counter
from pathlib import Path

import numpy as np


def main(root: str) -> int:
    infos = [json.loads(p.read_text()) for p in sorted(Path(root, "truth").glob("utt*.json"))]
    dur = np.array([i["duration_s"] for i in infos])
    phones = Counter(p for i in infos for p in i["phones"])
    leads = np.concatenate([i["bilabial_leads_s"] for i in infos]) * 1000
    shifts = np.array([i["edits"]["lip_shift_s"] for i in infos]) * 1000
    gaps = [g for i in infos for g in i["recording"]["gaps"]]
    motion = np.array([i["lip_motion_mm"] for i in infos])
    print(f"utterances: {len(infos)}; speech {dur.sum() / 60:.1f} min; "
          f"{dur.min():.2f}-{dur.max():.2f} s each (mean {dur.mean():.2f} s)")
    print(f"phones: {len(phones)} types incl. silence, {sum(phones.values())} tokens; fewest: "
          + ", ".join(f"{p} {n}" for p, n in sorted(phones.items(), key=lambda x: x[1])[:6]))
    p10, p90 = np.percentile(leads, [10, 90])
    print(f"lip lead at bilabial closing onset (ms, + = lips first): n={len(leads)}, "
          f"median {np.median(leads):.0f}, 10-90 % {p10:.0f} to {p90:.0f} "
          f"(spread {p90 - p10:.0f}), sd {leads.std():.0f}")
    print(f"per-utterance lip-tier shift (ms): sd {shifts.std():.1f}, "
          f"range {shifts.min():.0f} to {shifts.max():.0f}")
    print(f"gaps: {len(gaps)} ({np.mean([g['frames'] for g in gaps]) if gaps else 0:.0f} frames "
          f"on average); largest lip-marker range per utterance {motion.min():.1f}-"
          f"{motion.max():.1f} mm")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1] if len(sys.argv) > 1 else "data/vtl-de"))
