"""results.json, report.md and the figures of an experiment run (Tables 1-3, Figure 4).

results.json (schema "talkface-experiment-results", version 1)::

    {"schema": ..., "version": 1, "config": {...}, "versions": {...}, "corpus": {...},
     "run_seconds": float,
     "studies": {"table1" | "table3": {
         "ratio": float, "n_rotations": int, "n_utterances": int,
         "methods": {"<method>": {"kind": str, "config": [Na, Nv, async], "trajectory": str,
                                  "metrics": {"nm"|"ne"|"kl"|"r"|"rmse"|"lve":
                                              {"mean": float, "std": float,
                                               "per_utterance": {"<id>": float}}}}},
         "ttests": [{"a", "b", "mean_diff", "t", "df", "p", "p_bonferroni", "significant"}]}},
     "table2": {"<kind>": {"config": [...], "n_tokens": int, "entropy_bits": float,
                           "upper_bound_bits": float, "n_possible_paths": int,
                           "n_paths_seen": int, "most_frequent": {"path", "label", "share"},
                           "class_shares": {...}, "label_shares": {...}}},
     "figure4": {"utterance": str, "file": "figure4.png"}}
"""

from __future__ import annotations

import json
import platform
from collections import Counter, defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from talkface.evaluation.lips import plot_lip_curves
from talkface.io import atomic_output

PAPER_TABLE1 = {  # Xue et al. 2006, Table 1 ([3,3], MICSA 2, ratio 1.875:1)
    "Baseline": {"nm": .324, "ne": .058, "kl": .274, "r": .179},
    "I-HMM": {"nm": .280, "ne": .049, "kl": .231, "r": .440},
    "C-HMM": {"nm": .254, "ne": .044, "kl": .201, "r": .549},
    "P-HMM": {"nm": .251, "ne": .044, "kl": .193, "r": .559},
}
PAPER_TABLE2 = {"ihmm": (1.354, "APV3 (70%)"), "chmm": (2.985, "VCA (36%)"),
                "phmm": (2.592, "APV3 (29%)")}
PAPER_TABLE3 = {  # r by ([Na,Nv], MICSA), ratio 7:1
    "ihmm": {(3, 3, 1): .427, (3, 3, 2): .448, (4, 4, 1): .464, (4, 4, 2): .419, (4, 4, 3): .422},
    "chmm": {(3, 3, 1): .524, (3, 3, 2): .543, (4, 4, 1): .534, (4, 4, 2): .562, (4, 4, 3): .561},
    "phmm": {(3, 3, 1): .548, (3, 3, 2): .558, (4, 4, 1): .536, (4, 4, 2): .569, (4, 4, 3): .563},
}
KIND_NAMES = {"ihmm": "I-HMM", "chmm": "C-HMM", "phmm": "P-HMM"}
METRICS = ("nm", "ne", "kl", "r", "rmse", "lve")


def _method_name(res: dict, name: str) -> str:
    if res["kind"] == "baselines" or res["study"] == "table1":
        return name
    na, nv, a = res["config"]
    return f"{name} [{na},{nv}]/{a}"


def aggregate(results: list[dict]) -> dict[str, Any]:
    """Per study and method: every metric's mean, std and per-utterance values, and t-tests."""
    from talkface.evaluation.stats import paired_tests

    studies: dict[str, Any] = {}
    for study in sorted({r["study"] for r in results}):
        rs = [r for r in results if r["study"] == study]
        methods: dict[str, Any] = {}
        for r in rs:
            for name, per_utt in r["scores"].items():
                m = methods.setdefault(_method_name(r, name), {
                    "kind": r["kind"], "config": r["config"],
                    "trajectory": name.split(" ", 1)[1] if r["kind"] != "baselines" else "",
                    "per": defaultdict(dict)})
                for uid, vals in per_utt.items():
                    for k, v in vals.items():
                        m["per"][k][uid] = v
        for m in methods.values():
            per = m.pop("per")
            m["metrics"] = {k: {"mean": float(np.mean(list(v.values()))),
                                "std": float(np.std(list(v.values()), ddof=1))
                                if len(v) > 1 else 0.0,
                                "per_utterance": v} for k, v in per.items()}
        ids = sorted(set.intersection(*[set(m["metrics"]["r"]["per_utterance"])
                                        for m in methods.values()])) if methods else []
        scores = {n: np.array([m["metrics"]["r"]["per_utterance"][i] for i in ids])
                  for n, m in methods.items()}
        studies[study] = {
            "ratio": _ratio(rs), "n_rotations": len({r["rotation"] for r in rs}),
            "n_utterances": len(ids), "methods": methods,
            "ttests": paired_tests(scores) if len(scores) > 1 and len(ids) > 1 else [],
        }
    return studies


def _ratio(rs: list[dict]) -> float:
    r = rs[0]
    return round(len(r["train_ids"]) / max(1, len(r["test_ids"])), 3)


def table2(results: list[dict], config: tuple[int, int, int]) -> dict[str, Any]:
    from talkface.dbn import Topology
    from talkface.evaluation.paths import (
        class_shares,
        entropy_bound,
        format_path,
        most_frequent_path,
        n_paths,
        path_distribution,
        path_entropy,
        path_label,
    )

    topo = Topology(*config)
    out = {}
    for kind in ("ihmm", "chmm", "phmm"):
        tokens = [p for r in results if r["kind"] == kind and tuple(r["config"]) == config
                  and r["study"] == "table3" for p in r["paths"]]
        if not tokens:
            continue
        counts = path_distribution(tokens, topo)
        path, share = most_frequent_path(counts)
        labels = Counter()
        for p, c in counts.items():
            labels[path_label(p)] += c
        total = sum(counts.values())
        out[kind] = {
            "config": list(config), "n_tokens": total,
            "entropy_bits": path_entropy(counts), "upper_bound_bits": entropy_bound(topo),
            "n_possible_paths": n_paths(topo), "n_paths_seen": len(counts),
            "most_frequent": {"path": format_path(path), "label": path_label(path),
                              "share": share},
            "class_shares": class_shares(counts),
            "label_shares": {k: v / total for k, v in labels.most_common()},
            "path_counts": {format_path(p): c for p, c in counts.most_common()},
        }
    return out


def figure4(results: list[dict], out_dir: Path) -> dict[str, Any] | None:
    """Lip width and opening (mm) of one test sentence: recorded and every Table 1 method."""
    rs = [r for r in results if r["study"] == "table1"] or results
    if not rs:
        return None
    uid = sorted(rs[0]["test_ids"])[0]
    rec = next((r["recorded_lip_tracks"].get(uid) for r in rs
                if uid in r.get("recorded_lip_tracks", {})), None)
    if rec is None:
        return None
    curves = {}
    for r in rs:
        for name, tracks in r["lip_tracks"].items():
            if uid in tracks and tracks[uid] is not None and (
                    "spline" in name or r["kind"] == "baselines"):
                curves[_method_name(r, name)] = tracks[uid]
    plot_lip_curves(out_dir / "figure4.png", rec, curves, title=f"Figure 4: {uid}",
                    legend_columns=3)
    return {"utterance": uid, "file": "figure4.png"}


def versions() -> dict[str, str]:
    import numba
    import scipy

    from talkface import __version__

    return {"talkface": __version__, "python": platform.python_version(),
            "numpy": np.__version__, "scipy": scipy.__version__, "numba": numba.__version__}


def write_results(results: list[dict], out_dir: str | Path, *, config: dict, corpus: dict,
                  run_seconds: float, table2_config: tuple[int, int, int]) -> dict[str, Any]:
    out = Path(out_dir)
    doc = {"schema": "talkface-experiment-results", "version": 1, "config": config,
           "versions": versions(), "corpus": corpus, "run_seconds": round(run_seconds, 1),
           "task_seconds": round(sum(r["seconds"] for r in results), 1),
           "studies": aggregate(results), "table2": table2(results, table2_config),
           "figure4": figure4(results, out)}
    with atomic_output(out / "results.json") as tmp:
        tmp.write_text(json.dumps(doc, indent=1), encoding="utf-8")
    with atomic_output(out / "report.md") as tmp:
        tmp.write_text(render_report(doc), encoding="utf-8")
    return doc


def _fmt(x: float, nd: int = 3) -> str:
    return f"{x:.{nd}f}".replace("0.", ".", 1) if abs(x) < 1 else f"{x:.{nd}f}"


def render_report(doc: dict) -> str:
    lines = ["# talkface: the paper's experiment on " + doc["corpus"].get("name", "?"), "",
             f"Corpus: {doc['corpus'].get('root')} ({doc['corpus'].get('utterances')} "
             f"utterances). Run time {doc['run_seconds']:.0f} s wall clock "
             f"({doc['task_seconds']:.0f} s of task time). Versions: "
             + ", ".join(f"{k} {v}" for k, v in doc["versions"].items()) + ".", ""]
    st = doc["studies"]
    if "table1" in st:
        s = st["table1"]
        lines += [f"## Table 1: [3,3], asynchrony {doc['config']['table1_config'][2]}, "
                  f"training:testing {s['ratio']}:1 ({s['n_rotations']} rotations, "
                  f"{s['n_utterances']} test utterances)", "",
                  "Means over utterances (std in brackets); the paper's values beside ours.", "",
                  "| method | N-M | N-E | K-L | Corr | RMSE mm | LVE mm | paper N-M | N-E | K-L |"
                  " Corr |", "|---|---|---|---|---|---|---|---|---|---|---|"]
        for name, m in s["methods"].items():
            mt = m["metrics"]
            paper = PAPER_TABLE1.get(name.split(" ")[0] if "HMM" in name else
                                     ("Baseline" if name == "Baseline" else ""), {})
            cells = [f"{_fmt(mt[k]['mean'])} ({_fmt(mt[k]['std'])})" if k in mt else "-"
                     for k in ("nm", "ne", "kl", "r")]
            cells += [f"{mt[k]['mean']:.2f}" if k in mt else "-" for k in ("rmse", "lve")]
            cells += [_fmt(paper[k]) if k in paper else "" for k in ("nm", "ne", "kl", "r")]
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
        lines += ["", _ttest_lines(s["ttests"]), ""]
    if doc.get("table2"):
        lines += ["## Table 2: state paths, [3,3] with asynchrony 1", "",
                  "| | entropy (bits) | upper bound | paths seen | most frequent (share) |"
                  " paper entropy | paper DP |", "|---|---|---|---|---|---|---|"]
        for kind, t in doc["table2"].items():
            pe, pd = PAPER_TABLE2.get(kind, ("", ""))
            mf = t["most_frequent"]
            lines.append(f"| {KIND_NAMES[kind]} | {t['entropy_bits']:.3f} | "
                         f"{t['upper_bound_bits']:.3f} | {t['n_paths_seen']} of "
                         f"{t['n_possible_paths']} | {mf['label']} {mf['path']} "
                         f"({100 * mf['share']:.0f}%) | {pe} | {pd} |")
        lines += ["", "Path-class shares (definitions in docs/metrics.md):", "",
                  "| | " + " | ".join(next(iter(doc["table2"].values()))["class_shares"]) + " |",
                  "|---|" + "---|" * len(next(iter(doc["table2"].values()))["class_shares"])]
        for kind, t in doc["table2"].items():
            lines.append(f"| {KIND_NAMES[kind]} | " + " | ".join(
                f"{100 * v:.0f}%" for v in t["class_shares"].values()) + " |")
        lines.append("")
    if "table3" in st:
        s = st["table3"]
        lines += [f"## Table 3: Pearson r by model size and asynchrony, training:testing "
                  f"{s['ratio']}:1 ({s['n_rotations']} rotations)", ""]
        configs = sorted({tuple(m["config"]) for m in s["methods"].values()
                          if m["kind"] != "baselines"})
        from talkface.dbn import Topology

        lines.append("| method | " + " | ".join(
            f"[{a},{b}]/{c} ({Topology(a, b, c).n_states} states)" for a, b, c in configs) + " |")
        lines.append("|---|" + "---|" * len(configs))
        trajs = sorted({m["trajectory"] for m in s["methods"].values() if m["trajectory"]})
        for kind in ("ihmm", "chmm", "phmm"):
            for traj in trajs:
                cells = []
                for c in configs:
                    m = next((m for m in s["methods"].values() if m["kind"] == kind
                              and tuple(m["config"]) == c and m["trajectory"] == traj), None)
                    paper = PAPER_TABLE3[kind].get(c) if traj == "spline" else None
                    cell = _fmt(m["metrics"]["r"]["mean"]) if m else "-"
                    cells.append(cell + (f" (paper {_fmt(paper)})" if paper else ""))
                lines.append(f"| {KIND_NAMES[kind]} {traj} | " + " | ".join(cells) + " |")
        for name, m in s["methods"].items():
            if m["kind"] == "baselines":
                lines.append(f"| {name} | " + " | ".join(
                    [_fmt(m["metrics"]["r"]["mean"])] * len(configs)) + " |")
        lines += ["", _ttest_lines(s["ttests"], only_significant=True), ""]
    if doc.get("figure4"):
        lines += ["## Figure 4", "", f"![Figure 4]({doc['figure4']['file']})", ""]
    return "\n".join(lines)


def _ttest_lines(tests: list[dict], only_significant: bool = False) -> str:
    if not tests:
        return ""
    n = len(tests)
    rows = [t for t in tests if t["significant"] or not only_significant]
    head = (f"Paired t-tests on per-utterance r, Bonferroni over {n} pairs (alpha 0.05)"
            + (f"; the {len(rows)} significant pairs:" if only_significant else ":"))
    out = [head, "", "| a | b | mean diff | t | df | p (Bonferroni) | significant |",
           "|---|---|---|---|---|---|---|"]
    for t in rows:
        out.append(f"| {t['a']} | {t['b']} | {t['mean_diff']:+.3f} | {t['t']:.2f} | {t['df']} |"
                   f" {t['p_bonferroni']:.2g} | {'yes' if t['significant'] else 'no'} |")
    return "\n".join(out)
