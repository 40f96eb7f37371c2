"""The back-off report names each action once per stage (docs/dbn.md, "Back-off")."""

from __future__ import annotations

import numpy as np

from talkface.dbn import DBNConfig, Topology
from talkface.dbn.models import factored_arc_probs
from talkface.dbn.training import KIND_STRATEGIES, _Context, _Params


def test_a_tied_row_is_recorded_once_per_stage_whatever_its_visits():
    topo = Topology(3, 3, 2)
    rng = np.random.default_rng(2)
    K = topo.n_states
    cfg = DBNConfig(kind="phmm", n_states=(3, 3), max_async=2, min_trans_count=5.0)
    ctx = _Context(cfg, ("a",), np.ones(1), np.ones(1), np.ones(1), np.ones(1), [])
    even = np.full((1, K), 0.5)
    params = _Params(3, 3, 2, (1.0, 1.0), *([np.zeros((1, 3, 1))] * 4),
                     arc_p=factored_arc_probs(topo, even, even), step_a=even, step_v=even)
    for _ in range(4):  # four EM iterations of one stage: the expected visits change each time
        counts = rng.gamma(1.0, 3.0, size=(1, topo.n_arcs)) * 0.05
        KIND_STRATEGIES["phmm"].transition_mstep(params, counts, ctx, "embedded", False)
    tied = [r for r in ctx.records if r["code"] == "row-tied"]
    assert len(tied) == K  # one record per tied row, not one per iteration
    KIND_STRATEGIES["phmm"].transition_mstep(params, counts, ctx, "isolated", False)
    assert len([r for r in ctx.records if r["code"] == "row-tied"]) == 2 * K  # a new stage
