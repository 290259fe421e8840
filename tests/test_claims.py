"""The claims table (dreamer_sac/experiments/claims.py): the plan's verdict rules on hand-made
logs, with hand-computed intervals."""

from pathlib import Path

import numpy as np
import pytest

from dreamer_sac.experiments import claims
from dreamer_sac.experiments.claims import INCONCLUSIVE, NOT_REPRODUCED, PENDING, REPRODUCED
from dreamer_sac.experiments.report_logs import Logs, RunLog


def run(experiment, cell, seed, test=None, long=None, horizon=None, metrics=()):
    evals = {}
    if test is not None:
        evals["test"] = {"summary": {"return_mean": test}}
    if long is not None:
        evals["long"] = {"summary": long}
    config = {"algo": cell if experiment == "compare" else "dreamer-sac", "seed": seed,
              "dreamer_sac": {"horizon": 5 if horizon is None else horizon}}
    return RunLog(path=Path(f"{cell}/seed{seed}"), rel=f"{cell}/seed{seed}", config=config, metrics=list(metrics),
                  summary=None, evals=evals, gifs=[], group=cell, experiment=experiment, status="done")


def logs(runs, biases=()):
    return Logs(Path("."), list(runs), [], list(biases))


def test_interval_rule_and_how_parts_combine():
    assert claims.interval_verdict(0.1, 5.0) == REPRODUCED
    assert claims.interval_verdict(-5.0, -0.1) == NOT_REPRODUCED
    assert claims.interval_verdict(-1.0, 1.0) == INCONCLUSIVE
    assert claims.interval_verdict(float("nan"), 1.0) == INCONCLUSIVE
    assert claims.combine([REPRODUCED, REPRODUCED]) == REPRODUCED
    assert claims.combine([REPRODUCED, INCONCLUSIVE]) == INCONCLUSIVE
    assert claims.combine([REPRODUCED, PENDING]) == PENDING
    assert claims.combine([NOT_REPRODUCED, PENDING]) == NOT_REPRODUCED  # a reversal stands whatever waits
    assert claims.combine([]) == PENDING


def test_ordering_is_mean_a_minus_mean_b_with_a_pending_arm_below_plan():
    o = claims.ordering([10.0, 11.0, 12.0], [1.0, 2.0, 3.0], planned=3, name="A > B")
    # each arm's resampled mean lies in [min, max]: the difference in [7, 11], mean 9
    assert o["diff"] == pytest.approx(9.0) and 7.0 <= o["low"] < 9.0 < o["high"] <= 11.0
    assert o["verdict"] == REPRODUCED and o["a"]["n"] == 3 and o["a"]["values"] == [10.0, 11.0, 12.0]
    assert claims.ordering([10.0, 11.0], [1.0, 2.0, 3.0], planned=3)["verdict"] == PENDING
    assert claims.ordering([1.0, 2.0], [10.0, 11.0], planned=2)["verdict"] == NOT_REPRODUCED
    # lower is better (collisions per km): A's smaller numbers win
    assert claims.ordering([0.5, 0.6], [2.0, 2.5], planned=2, higher_is_better=False)["verdict"] == REPRODUCED
    assert claims.ordering([], [1.0], planned=1)["verdict"] == PENDING
    # one seed against three: the difference is shown, no interval, and the verdict waits
    one = claims.ordering([319.2], [297.7, 291.6, 313.4], planned=3, name="A > B")
    assert one["diff"] == pytest.approx(319.2 - 300.9) and one["low"] is None and one["high"] is None
    assert one["verdict"] == PENDING
    assert "difference 18.3 (no interval below 2 seeds an arm)" in claims._part_text(one)


def test_claim1_orders_the_four_algorithms_on_the_final_test_return():
    table = {"dreamer-sac": [300, 310, 305], "dreamerv3": [200, 190, 210], "sac": [250, 240, 260], "ppo": [0, 5, -5]}
    result = claims._claim1(logs(run("compare", algo, 10 + i, test=v) for algo, vs in table.items()
                                 for i, v in enumerate(vs)))
    verdicts = {p["name"]: p["verdict"] for p in result["parts"]}
    assert verdicts == {"Dreamer-SAC > DreamerV3": REPRODUCED, "DreamerV3 > SAC": NOT_REPRODUCED, "SAC > PPO": REPRODUCED}
    assert result["verdict"] == NOT_REPRODUCED
    assert result["parts"][0]["diff"] == pytest.approx(305.0 - 200.0)
    assert result["parts"][0]["paper_values"] == [371.4, 189.2]


def test_claim2_fewer_events_is_better_and_longer_distance_is_better():
    def long(c, o, avg, mx):
        return {"collision_per_km": c, "out_of_road_per_km": o, "avg_distance_m": avg, "max_distance_m": mx}

    runs = [run("compare", "dreamer-sac", s, long=long(1.0 + d, 1.0, 300 + d, 900)) for s, d in ((10, 0), (11, 0.1), (12, 0.2))]
    for algo in ("dreamerv3", "sac", "ppo"):
        runs += [run("compare", algo, s, long=long(3.0 + d, 1.0, 100 + d, 950)) for s, d in ((10, 0), (11, 0.1), (12, 0.2))]
    result = claims._claim2(logs(runs))
    by_metric = {}
    for p in result["parts"]:
        by_metric.setdefault(p["name"].split(":")[0], set()).add(p["verdict"])
    # out of road equal (interval is exactly 0: inconclusive), max distance reversed
    assert by_metric == {"Collision (/km)": {REPRODUCED}, "Out-of-road (/km)": {INCONCLUSIVE},
                         "Avg Dist (m)": {REPRODUCED}, "Max Dist (m)": {NOT_REPRODUCED}}
    assert result["verdict"] == NOT_REPRODUCED


def test_claim3_and_5_share_the_compare_dreamer_sac_at_the_grids_seeds():
    runs = [run("compare", "dreamer-sac", s, test=300.0 + s) for s in (10, 11, 12)]  # seed 12 is not in the grids
    runs += [run("horizon", f"H{h}", s, test=v + s, horizon=h) for h, v in ((0, -5.0), (20, 350.0)) for s in (10, 11)]
    runs += [run("ablation", "A5", s, test=100.0 + s) for s in (10, 11)]
    runs += [run("ablation", "A4", s, test=250.0 + s) for s in (10,)]
    c3 = claims._claim3(logs(runs))
    h5 = c3["parts"][0]["a"]
    assert h5["values"] == [310.0, 311.0]  # seeds 10 and 11 only
    assert [p["verdict"] for p in c3["parts"]] == [REPRODUCED, NOT_REPRODUCED] and c3["verdict"] == NOT_REPRODUCED
    assert c3["h0"]["mean"] == pytest.approx(-5.0 + 10.5)
    c5 = {p["name"]: p for p in claims._claim5(logs(runs))["parts"]}
    a5 = c5["A5 collapses (A3 > A5 and mean(A5) < mean(A3) / 4)"]
    assert a5["diff"] == pytest.approx(310.5 - 110.5)
    assert a5["verdict"] == INCONCLUSIVE  # A3 > A5 holds, but 110.5 is not below 310.5 / 4
    assert c5["A3 > A4"]["verdict"] == PENDING  # one seed of A4 against the plan's two
    runs = [r for r in runs if r.group != "A5"] + [run("ablation", "A5", s, test=-5.0 + s) for s in (10, 11)]
    collapsed = {p["name"]: p for p in claims._claim5(logs(runs))["parts"]}
    assert collapsed["A5 collapses (A3 > A5 and mean(A5) < mean(A3) / 4)"]["verdict"] == REPRODUCED


def test_claim4_spearman_over_the_horizon_runs_on_the_last_4000_steps():
    def metrics(level):  # early lines must not count: only steps >= 36,000 of 40,000
        return [{"step": 10_000, "train/sac/q_mean": 1e6, "train/sac/q_std": 1e6, "train/wm/total_loss": -1e6},
                {"step": 40_000, "train/sac/q_mean": level, "train/sac/q_std": -level, "train/wm/total_loss": 1.0}]

    runs = [run("compare", "dreamer-sac", s, test=1.0, metrics=metrics(5 + s / 100)) for s in (10, 11)]
    runs += [run("horizon", f"H{h}", s, test=1.0, horizon=h, metrics=metrics(h + s / 100))
             for h in (0, 1, 10, 20) for s in (10, 11)]
    parts = {p["name"]: p for p in claims._claim4(logs(runs))["parts"]}
    q = parts["Q mean grows with H"]
    # a perfect order, but H ties within each pair of seeds: rho = 1 - 6 * sum(d^2) / (n^3 - n) with d = 0.5
    assert q["runs"] == 10 and q["rho"] == pytest.approx(1 - 6 * 10 * 0.25 / 990, abs=0.002)
    assert q["p"] < 0.05 and q["verdict"] == REPRODUCED
    assert sorted(v for _h, v in q["values"])[0] == pytest.approx(0.10)  # the late line, not the early 1e6
    assert parts["Q std grows with H"]["verdict"] == NOT_REPRODUCED
    assert parts["world-model loss grows with H"]["verdict"] == INCONCLUSIVE  # constant: rho undefined
    assert claims._claim4(logs(runs[:-1]))["parts"][0]["verdict"] == PENDING  # 9 of the 10 runs


def test_claim6_reads_the_bias_tests_with_each_rules_direction():
    tests = {"cosine_feature_change": {"mean": -0.1, "low": -0.2, "high": -0.05, "n": 100},
             "reward_mae_change": {"mean": 0.3, "low": -0.1, "high": 0.7, "n": 100},
             "rare_negative_share_diff": {"mean": -0.01, "low": -0.02, "high": -0.001, "n": 100},
             "rare_negative_pred_share": 0.0, "rare_negative_real_share": 0.01, "rare_negative_real_rows": 1}
    result = claims._claim6(logs([], biases=[("bias", {"algo": "dreamer-sac", "tests": tests, "run": "r", "step": 1})]))
    assert [p["verdict"] for p in result["parts"]] == [REPRODUCED, INCONCLUSIVE, NOT_REPRODUCED]
    assert result["verdict"] == NOT_REPRODUCED and result["bias"]["rare_negative_real_rows"] == 1
    assert claims._claim6(logs([]))["verdict"] == PENDING


def test_report_puts_the_claims_first_and_writes_claims_json(tmp_path):
    import json

    from dreamer_sac.experiments.report import Report

    rep = Report(logs([run("compare", "sac", 10, test=1.0)]))
    text = rep.render()
    assert text.index("## The paper's claims") < text.index("## Runs")
    assert "| **1. Fig. 3: Dreamer-SAC > DreamerV3 > SAC > PPO (final policy, test return)** |" in text
    assert [c["id"] for c in rep.claim_results] == [1, 2, 3, 4, 5, 6]
    json.dumps(rep.claim_results)  # JSON-able
    assert Report(logs([run(None, "sac", 0, test=1.0)])).render().count("## The paper's claims") == 0
    assert np.isfinite(rep.claim_results[0]["parts"][2]["a"]["mean"])


def test_report_links_the_results_readme_beside_the_claims_only_where_there_is_one(tmp_path):
    from dreamer_sac.experiments.report import Report

    def rendered():
        return Report(Logs(tmp_path, [run("compare", "sac", 10, test=1.0)], [], [])).render()

    link = "what we think explains it: [README.md](README.md)."
    assert link not in rendered()
    (tmp_path / "README.md").write_text("# Reproduction\n")
    text = rendered()
    assert link in text and text.index(link) < text.index("## Runs")
