"""tools/bench_candidates.py and tools/bench_silhouette_fit.py: their summaries of per-object records."""

from __future__ import annotations

import pytest

from conftest import load_tool

BC = load_tool("bench_candidates")
BF = load_tool("bench_silhouette_fit")


def test_the_candidates_summary_separates_the_choice_from_the_ceiling():
    recs = [  # two objects, three candidates each: silhouette scores and the GT's F
        {"object": "a", "bench_fscore": 0.6, "chosen": 1, "iou": [0.5, 0.9, 0.9], "fscore": [0.9, 0.6, 0.7]},
        {"object": "b", "bench_fscore": 0.8, "chosen": 0, "iou": [0.8, 0.7, 0.6], "fscore": [0.8, 0.7, 0.6]},
    ]
    r = BC.report(recs)
    assert r["chosen"] == pytest.approx(0.7) and r["oracle"] == pytest.approx(0.85)
    assert r["mean"] == pytest.approx((2.2 + 2.1) / 6) and r["worst"] == pytest.approx(0.6)
    # the first k candidates, chosen by the score (the first of equals): k=1 a 0.9, b 0.8; k>=2 a picks 0.6
    assert r["first_k"] == pytest.approx([0.85, 0.7, 0.7])
    assert r["oracle_first_k"] == pytest.approx([0.85, 0.85, 0.85])
    assert r["chosen_is_best"] == 1 and r["at_0.85"] == {"chosen": 0, "oracle": 1}
    # a: scores and F disagree (rank correlation -0.87), b: they agree (1.0)
    assert r["spearman_iou_f_mean"] == pytest.approx((-0.8660254 + 1.0) / 2, abs=1e-6)


def test_the_fit_summary_pairs_before_and_after():
    recs = [{"object": "a", "before": [0.5, 0.10, 0.6], "after": [0.9, 0.05, 0.8], "fit_s": 2.0},
            {"object": "b", "before": [0.8, 0.06, 0.9], "after": [0.79, 0.06, 0.9], "fit_s": 4.0},
            {"object": "c", "before": [0.7, 0.07, 0.9], "after": [0.6, 0.08, 0.9], "fit_s": 3.0}]
    r = BF.report(recs)
    assert r["before_fscore"] == pytest.approx(2.0 / 3) and r["after_fscore"] == pytest.approx(2.29 / 3)
    assert r["paired_dF"] == pytest.approx((0.4 - 0.01 - 0.1) / 3)
    assert (r["better"], r["worse"]) == (1, 1) and r["fit_s"] == pytest.approx(3.0)
