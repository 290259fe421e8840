"""`dreamer-sac report` on synthetic logs with known numbers, and the bootstrap statistics."""

import json
import re
from pathlib import Path

import numpy as np
import pytest

from dreamer_sac.cli import main as cli_main
from dreamer_sac.experiments import paper_numbers
from dreamer_sac.experiments.report import collect, write_report
from dreamer_sac.experiments.stats import bootstrap_ci, common_grid, fmt_ci, smooth
from dreamer_sac.presets import resolve

pytestmark = pytest.mark.usefixtures("one_thread")


# ----------------------------------------------------------------------------- statistics
def test_bootstrap_ci_on_known_data():
    assert bootstrap_ci([2.5, 2.5, 2.5]) == (2.5, 2.5, 2.5)  # constant seeds: zero width
    assert bootstrap_ci([7.0]) == (7.0, 7.0, 7.0)
    # two seeds: resampled means are 0, 5 or 10 with probability 1/4, 1/2, 1/4 -> the 95% interval is [0, 10]
    assert bootstrap_ci([0.0, 10.0], n=4000) == (5.0, 0.0, 10.0)
    values = np.random.default_rng(1).normal(10.0, 2.0, size=8)
    mean, low, high = bootstrap_ci(values, seed=3)
    assert mean == pytest.approx(values.mean()) and low < mean < high
    assert low > values.min() and high < values.max()
    assert bootstrap_ci(values, seed=3) == (mean, low, high)  # seeded
    wide = bootstrap_ci(values, confidence=0.99, seed=3)
    assert wide[1] <= low and wide[2] >= high
    # 2-D: one interval per point; a constant point has zero width; NaNs are ignored per point
    m, lo, hi = bootstrap_ci(np.array([[1.0, 4.0, np.nan], [3.0, 4.0, 6.0], [2.0, 4.0, np.nan]]))
    np.testing.assert_allclose(m, [2.0, 4.0, 6.0])
    assert lo[1] == hi[1] == 4.0 and lo[2] == hi[2] == 6.0 and lo[0] < 2.0 < hi[0]
    assert all(np.isnan(bootstrap_ci([np.nan, np.nan])))


def test_curves_are_interpolated_onto_the_common_steps():
    grid, ys = common_grid([([0, 100], [0.0, 10.0]), ([50, 150, 200], [5.0, 15.0, 20.0])], num=3)
    np.testing.assert_allclose(grid, [50, 75, 100])  # the range both seeds cover
    np.testing.assert_allclose(ys, [[5.0, 7.5, 10.0], [5.0, 7.5, 10.0]])
    grid, ys = common_grid([([0, 10], [1.0, 1.0]), ([20, 30], [2.0, 2.0])], num=4)  # disjoint: the union
    assert grid[0] == 0 and grid[-1] == 30 and np.isnan(ys[0, -1]) and np.isnan(ys[1, 0])
    np.testing.assert_allclose(smooth([1.0, 3.0, 5.0, 7.0], 2), [1.0, 2.0, 4.0, 6.0])
    assert fmt_ci(1.5, 1.0, 2.0, 2) == "1.50 [1.00, 2.00]" and fmt_ci(3.0, 3.0, 3.0) == "3.0"


# ----------------------------------------------------------------------------- synthetic logs
def make_run(path: Path, algo="dreamer-sac", seed=0, preset="cpu", sets=(), returns=None, evals=None,
             q_mean=1.0, steps=1000):
    path.mkdir(parents=True, exist_ok=True)
    (path / "config.json").write_text(json.dumps(resolve(algo, preset, list(sets), seed=seed).to_dict()))
    returns = returns if returns is not None else [(s, s / 10.0 + seed) for s in range(100, steps + 1, 100)]
    with open(path / "metrics.jsonl", "w") as f:
        for step, ret in returns:
            f.write(json.dumps({"step": step, "time": 0.0, "train/episode/return": ret}) + "\n")
        for step in range(250, steps + 1, 250):
            late = step > 0.8 * steps
            f.write(json.dumps({"step": step, "time": 0.0, "train/sac/q_mean": q_mean if late else -100.0,
                                "train/sac/q_std": 0.5 if late else 9.0, "train/wm/total_loss": 10.0 + q_mean,
                                "train/steps_per_s": 20.0, "train/wall_time": 0.6 * step}) + "\n")
    (path / "train_summary.json").write_text(json.dumps({"stop_reason": "total_steps",
                                                         "counters": {"step": steps, "updates": 250, "wall_time": 600.0},
                                                         "final_eval": {"return_mean": -999.0}}))
    for scenarios, summary in (evals or {}).items():
        full = {"episodes": 50.0, "return_mean": 0.0, "success_rate": 0.0, "collision_per_km": 0.0,
                "out_of_road_per_km": 0.0, "avg_speed_kmh": 0.0, "avg_distance_m": 0.0, "max_distance_m": 0.0}
        full.update(summary)
        (path / f"eval_{scenarios}.json").write_text(json.dumps({"scenarios": scenarios, "algo": algo, "summary": full}))


def write_grid(root: Path, experiment: str, cells, seeds: int, preset="cpu", machine="test box, 2 CPU cores"):
    runs = {f"{c}/seed{k}": {"cell": c, "seed": k, "dir": f"{c}/seed{k}", "status": "done"}
            for c, _algo in cells for k in range(seeds)}
    (root / "grid.json").write_text(json.dumps({
        "experiment": experiment, "preset": preset, "seeds": seeds, "machine": machine,
        "cells": [{"name": c, "algo": a, "overrides": {}, "label": c} for c, a in cells], "runs": runs}))


TABLE2_OURS = {  # per algo: (seed 0, seed 1) collision /km; the other metrics are constant over seeds
    "dreamer-sac": ((1.0, 2.0), {"out_of_road_per_km": 0.75, "avg_speed_kmh": 22.25, "avg_distance_m": 300.5,
                                 "max_distance_m": 900.0}),
    "dreamerv3": ((3.0, 3.0), {"out_of_road_per_km": 1.5, "avg_speed_kmh": 40.0, "avg_distance_m": 200.0,
                               "max_distance_m": 500.0}),
    "sac": ((0.5, 1.5), {"out_of_road_per_km": 9.0, "avg_speed_kmh": 27.0, "avg_distance_m": 90.0,
                         "max_distance_m": 340.0}),
    "ppo": ((4.0, 2.0), {"out_of_road_per_km": 4.0, "avg_speed_kmh": 25.0, "avg_distance_m": 130.0,
                         "max_distance_m": 370.0}),
}


def fake_bias(horizon=5, n=6):
    rng = np.random.default_rng(0)
    real = rng.normal(size=(horizon + 1, n)).round(4).tolist()
    pred = (np.array(real) + 0.1).tolist()
    depth = list(range(horizon + 1))
    return {"depth": depth, "horizon": horizon, "num_trajectories": n, "context": 5, "sample": False,
            "algo": "dreamer-sac", "run": "ablation/A3/seed0", "step": 1000, "machine": "bias box",
            "cosine_deter": [1.0 - 0.05 * d for d in depth], "cosine_deter_std": [0.0] * (horizon + 1),
            "cosine_feature": [1.0 - 0.1 * d for d in depth], "cosine_feature_std": [0.01] * (horizon + 1),
            "reward_mae": [0.25 * d for d in depth], "reward_mae_std": [0.1] * (horizon + 1),
            "reward_real_std": [1.0] * (horizon + 1), "reward_pred_std": [1.5] * (horizon + 1),
            "reward_real_mean": [0.0] * (horizon + 1), "reward_pred_mean": [0.1] * (horizon + 1),
            "reward_real": real, "reward_pred": pred}


@pytest.fixture
def paper_tree(tmp_path):
    root = tmp_path / "paper"
    compare = root / "compare"
    for algo, (collisions, rest) in TABLE2_OURS.items():
        for seed, col in enumerate(collisions):
            make_run(compare / algo / f"seed{seed}", algo, seed,
                     evals={"long": {"collision_per_km": col, **rest},
                            "test": {"return_mean": 100.0 + 10 * seed}})
    write_grid(compare, "compare", [(a, a) for a in TABLE2_OURS], 2)
    (compare / "dreamer-sac" / "seed0" / "eval_long.gif").write_bytes(b"GIF89a")
    horizon = root / "horizon"
    test_returns = {0: (-2.0, -4.0), 5: (300.0, 350.0), 20: (250.0, 250.0)}
    for h, rets in test_returns.items():
        for seed, ret in enumerate(rets):
            make_run(horizon / f"H{h}" / f"seed{seed}", sets=[f"dreamer_sac.horizon={h}"], seed=seed,
                     q_mean=float(h), evals={"test": {"return_mean": ret}})
    write_grid(horizon, "horizon", [(f"H{h}", "dreamer-sac") for h in test_returns], 2)
    ablation = root / "ablation"
    for i, row_id in enumerate(paper_numbers.TABLE3):
        make_run(ablation / row_id / "seed0", evals={"test": {"return_mean": 100.0 + i}})
    write_grid(ablation, "ablation", [(r, "dreamer-sac") for r in paper_numbers.TABLE3], 1)
    (ablation / "bias.json").write_text(json.dumps(fake_bias()))
    return root


def _row(text: str, first_cell: str) -> str:
    rows = [line for line in text.splitlines() if line.startswith(f"| {first_cell} |")]
    assert rows, f"no table row starting with {first_cell!r}"
    return rows[0]


def test_report_of_a_full_grid_tree_has_every_section_figure_and_number(paper_tree):
    assert cli_main(["report", str(paper_tree)]) == 0
    text = (paper_tree / "report.md").read_text()
    for heading in ("## Runs", "## Training curves (paper Fig. 3)", "## Evaluation", "## Table 2",
                    "## Effect of the rollout horizon", "## Table 3", "## Model bias", "## Driving videos"):
        assert heading in text, heading
    assert "_Skipped" not in text
    figures = sorted(p.name for p in (paper_tree / "figures").glob("*.png"))
    assert figures == ["bias_curves.png", "bias_hist.png", "horizon_return.png", "horizon_stats.png",
                       "training_ablation.png", "training_ablation_wall.png", "training_compare.png",
                       "training_compare_wall.png", "training_horizon.png", "training_horizon_wall.png"]
    for name in figures:
        assert f"](figures/{name})" in text and (paper_tree / "figures" / name).stat().st_size > 1000
    assert "test box, 2 CPU cores" in text and "`cpu`" in text

    # Table 2: ours (mean [CI] over the two seeds) beside the paper's row, for every method
    for algo, (collisions, rest) in TABLE2_OURS.items():
        row = _row(text.split("## Table 2")[1], algo)
        lo, hi = sorted(collisions)
        ours = f"{np.mean(collisions):.2f}" if lo == hi else f"{np.mean(collisions):.2f} [{lo:.2f}, {hi:.2f}]"
        assert f"| {ours} | {paper_numbers.TABLE2[algo]['collision_per_km']:.2f} |" in row
        assert f"| {rest['out_of_road_per_km']:.2f} | {paper_numbers.TABLE2[algo]['out_of_road_per_km']:.2f} |" in row
        for metric in ("avg_speed_kmh", "avg_distance_m", "max_distance_m"):
            assert f"| {rest[metric]:.1f} | {paper_numbers.TABLE2[algo][metric]:.1f} |" in row
    # final returns beside the paper's, from eval_test.json (not the summary's final_eval)
    row = _row(text.split("## Training curves")[1], "dreamer-sac")
    assert "105.0 [100.0, 110.0]" in row and "371.4" in row and "-999" not in text
    # horizon: test return per H with the paper's quoted values; Q mean over the last 20% of training only
    hsec = text.split("## Effect of the rollout horizon")[1].split("## Table 3")[0]
    assert "| -3.0 [-4.0, -2.0] | -2.6 |" in _row(hsec, "0")
    assert "| 325.0 [300.0, 350.0] | 371.4 | 5.00 | 0.50 |" in _row(hsec, "5")
    assert "| 250.0 | 285.6 | 20.00 |" in _row(hsec, "20")
    # Table 3: every row with its configuration, our return and the paper's
    t3 = text.split("## Table 3")[1].split("## Model bias")[0]
    for i, (row_id, spec) in enumerate(paper_numbers.TABLE3.items()):
        assert f"| {100.0 + i:.1f} | {spec['return']:.1f} |" in _row(t3, row_id)
    assert "| reward + cont |" in _row(t3, "A5") and "gaussian" in _row(t3, "A8")
    # model bias: our per-depth numbers with the paper's at depths 1 and 5
    bsec = text.split("## Model bias")[1]
    assert "| 0.950 | 0.900 | 0.438 | 0.250 | 0.855 |" in _row(bsec, "1")
    assert "| 0.750 | 0.500 | 0.371 | 1.250 | 3.698 |" in _row(bsec, "5")
    assert "](compare/dreamer-sac/seed0/eval_long.gif)" in text


def test_runs_are_grouped_by_grid_cell(paper_tree):
    logs = collect(paper_tree)
    assert len(logs.runs) == 8 + 6 + 8 and len(logs.grids) == 3 and len(logs.biases) == 1
    by_rel = {r.rel: r for r in logs.runs}
    assert by_rel["horizon/H5/seed1"].group == "H5" and by_rel["horizon/H5/seed1"].experiment == "horizon"
    assert by_rel["compare/sac/seed0"].group == "sac" and by_rel["ablation/A7/seed0"].experiment == "ablation"
    assert by_rel["horizon/H20/seed0"].late_mean("train/sac/q_mean") == 20.0


def test_demo_report_has_the_curve_the_eval_table_and_the_gif_and_notes_the_rest(tmp_path):
    demo = tmp_path / "runs" / "demo"
    make_run(demo / "dreamer-sac", evals={"test": {"return_mean": 42.5, "collision_per_km": 1.25}})
    (demo / "dreamer-sac" / "eval_test.gif").write_bytes(b"GIF89a")
    path, figures = write_report(demo)
    text = path.read_text()
    assert [f.name for f in figures] == ["training_runs.png"] and figures[0].exists()
    row = _row(text.split("## Evaluation")[1], "dreamer-sac")
    assert "| 42.5 |" in row and "| 1.25 |" in row
    assert "](dreamer-sac/eval_test.gif)" in text
    for note in ("no eval_long.json", "no horizon grid", "no ablation grid", "no bias.json"):
        assert note in text
    assert len(re.findall(r"^_Skipped: .*\._$", text, flags=re.M)) == 4
    assert "not recorded in these logs" in text  # no grid.json or training log names the machine


def test_report_of_a_single_run_directory(tmp_path):
    run = tmp_path / "sac-cpu-seed3"
    make_run(run, algo="sac", seed=3, evals={"test": {"return_mean": 12.0}})
    path, _ = write_report(run)
    text = path.read_text()
    assert "| `.` | sac | sac | cpu | 3 |" in text
    assert "| 12.0 | 134.5 |" in _row(text.split("## Training curves")[1], "sac")


def test_wall_time_axis_interpolates_from_periodic_lines(tmp_path):
    from dreamer_sac.experiments.report import collect

    make_run(tmp_path / "r", steps=1000)
    run = collect(tmp_path).runs[0]
    # wall_time = 0.6 s per step -> 500 steps = 300 s = 5 min
    np.testing.assert_allclose(run.wall_minutes(np.array([250.0, 500.0, 1000.0])), [2.5, 5.0, 10.0])


def test_best_and_sampled_evaluations_do_not_replace_the_plain_one(tmp_path):
    """eval_test_best.json and eval_test_stochastic.json hold the test scenarios too: the report keeps
    each under its file's label, so the `test` table is eval_test.json's and says which checkpoint."""
    run = tmp_path / "demo" / "dreamer-sac"
    make_run(run, evals={"test": {"return_mean": 42.5}})
    full = {"episodes": 50.0, "return_mean": 0.0, "success_rate": 0.0, "collision_per_km": 0.0,
            "out_of_road_per_km": 0.0, "avg_speed_kmh": 0.0, "avg_distance_m": 0.0, "max_distance_m": 0.0}
    for label, ret, extra in (("test_best", 99.5, {"checkpoint_kind": "best"}),
                              ("test_stochastic", 7.5, {"policy": "stochastic"})):
        (run / f"eval_{label}.json").write_text(json.dumps({"scenarios": "test", "algo": "dreamer-sac", **extra,
                                                             "summary": {**full, "return_mean": ret}}))
    logs = collect(tmp_path / "demo")
    assert sorted(logs.runs[0].evals) == ["test", "test_best", "test_stochastic"]
    assert logs.runs[0].evals["test"]["summary"]["return_mean"] == 42.5
    text = write_report(tmp_path / "demo")[0].read_text()
    assert "### `test` scenarios (deterministic policy; newest checkpoint)" in text
    assert "### `test` scenarios (deterministic policy; validation-selected checkpoint (RUN/best); file `eval_test_best.json`)" in text
    assert "### `test` scenarios (sampled policy; newest checkpoint; file `eval_test_stochastic.json`)" in text


def test_adaptive_horizon_runs_get_their_section_and_figure(tmp_path):
    """Runs with the adaptive horizon's metrics get the effective-horizon figure and a table of the
    run means; a report without such runs has no such section."""
    for seed, (h, cut) in enumerate([(4.0, 0.5), (6.0, 0.3)]):
        run = tmp_path / "adaptive" / f"seed{seed}"
        make_run(run, seed=seed, sets=["dreamer_sac.horizon_mode=adaptive", "dreamer_sac.max_horizon=15"])
        with open(run / "metrics.jsonl", "a") as f:
            for step in (250, 500, 750, 1000):
                f.write(json.dumps({"step": step, "time": 0.0, "train/imagine/effective_horizon_mean": h,
                                    "train/imagine/cut_early_share": cut}) + "\n")
    make_run(tmp_path / "fixed" / "seed0")
    path, figures = write_report(tmp_path)
    text = path.read_text()
    assert "## Adaptive imagination horizon" in text
    assert any(f.name == "adaptive_horizon.png" and f.exists() for f in figures)
    row = _row(text.split("## Adaptive imagination horizon")[1], "adaptive")
    assert "| 2 | 5.00 [4.00, 6.00] | 0.40 [0.30, 0.50] |" in row
    assert "fixed" not in text.split("## Adaptive imagination horizon")[1].split("##")[0]
    plain, _ = write_report(tmp_path / "fixed")
    assert "Adaptive imagination horizon" not in plain.read_text()
