"""``dreamer-sac report DIR``: every figure and table of the paper's Sec. 4 from the logs in DIR.

Reads only logs -- ``config.json``, ``metrics.jsonl``, ``train_summary.json``, ``eval_*.json``,
``grid.json``, ``bias.json`` (and links ``eval_*.gif``) -- anywhere under DIR, which may be a grid
output, a single run, or a folder of runs. Writes ``DIR/report.md`` and ``DIR/figures/*.png``.
Every paper table is printed with the paper's numbers (:mod:`paper_numbers`) in a column beside
ours; means over seeds carry a 95% percentile-bootstrap interval (:mod:`stats`). A section whose
logs are missing is skipped with a one-line note.

Runs are grouped by their grid cell (``grid.json``); a run outside a grid is grouped by its folder
(``X/seed<k>`` -> ``X``) or, for DIR itself, by its algorithm.

Modules: ``report_logs`` (reading the logs), ``report_figures`` (plots) and this one (tables, the
markdown, ``write_report``); import everything from here.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from dreamer_sac.experiments import paper_numbers as paper
from dreamer_sac.training.evaluation import END_STATES
from dreamer_sac.experiments.stats import bootstrap_ci, finite_or_nan, fmt_ci
from dreamer_sac.utils.atomic import atomic_write_text
from dreamer_sac.utils.rundir import RunDir

# reading the logs and the figures; every name is re-exported from here (old import paths)
from dreamer_sac.experiments.report_logs import (REPORT_FILE, FIGURE_DIR, RETURN_KEY, STAT_KEYS, STAT_TITLES,
                                                 LAST_FRACTION, SMOOTH_EPISODES, _SEED_DIR, _MACHINE_LINE,
                                                 RunLog, _read_json, _visible, _rel, load_run, GridLog, Logs,
                                                 collect, _machines, grouped)  # noqa: F401
from dreamer_sac.experiments.report_figures import (_pyplot, _save, training_curve, plot_training_curves,
                                                    plot_horizon, plot_horizon_stats, _floats, _bias_panel,
                                                    plot_bias)  # noqa: F401


# ----------------------------------------------------------------------------- tables
def _ci_of(values: Sequence[float]) -> Tuple[float, float, float]:
    return bootstrap_ci(np.asarray(values, np.float64))


def _paper_cell(value: Optional[float], digits: int) -> str:
    return "—" if value is None else f"{value:.{digits}f}"


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines) + "\n"


EVAL_COLUMNS = (("return_mean", "Return", 1), ("success_rate", "Success", 2), ("collision_per_km", "Collision (/km)", 2),
                ("out_of_road_per_km", "Out-of-road (/km)", 2), ("avg_speed_kmh", "Avg speed (km/h)", 1),
                ("avg_distance_m", "Avg dist (m)", 1), ("max_distance_m", "Max dist (m)", 1))
# the eval JSON's checkpoint_kind, as the evaluation section names it
CHECKPOINT_KINDS = {"best": "validation-selected checkpoint (RUN/best)", "latest": "newest checkpoint"}


def _eval_values(runs: Sequence[RunLog], scenarios: str, key: str) -> List[float]:
    return [finite_or_nan(r.evals[scenarios]["summary"].get(key)) for r in runs if scenarios in r.evals]


def _paper_algo(name: str, runs: Sequence[RunLog]) -> Optional[str]:
    """The paper row a group stands for: a method's default configuration (compare cell or lone run)."""
    algo = runs[0].algo
    if algo not in paper.FINAL_RETURN:
        return None
    if all(r.experiment == "compare" for r in runs) or (name == algo and all(r.experiment is None for r in runs)):
        return algo
    return None


# ----------------------------------------------------------------------------- the report
class Report:
    def __init__(self, logs: Logs):
        self.logs = logs
        self.root = logs.root
        self.fig_dir = self.root / FIGURE_DIR
        self.parts: List[str] = []
        self.skipped: List[str] = []
        self.figures: List[Path] = []
        self.claim_results: Optional[List[dict]] = None

    # helpers
    def add(self, text: str) -> None:
        """One markdown block (heading, paragraph, list or table); blocks are separated by a blank line."""
        self.parts.append(text.strip("\n"))

    def skip(self, section: str, why: str) -> None:
        self.skipped.append(section)
        self.add(f"_Skipped: {why}._")

    def figure(self, path: Optional[Path], caption: str) -> None:
        if path is None:
            return
        self.figures.append(path)
        self.add(f"![{caption}]({path.relative_to(self.root).as_posix()})\n\n*{caption}*")

    # sections
    def header(self) -> None:
        logs = self.logs
        presets = sorted({r.preset for r in logs.runs} | {str(g.data.get("preset")) for g in logs.grids if g.data.get("preset")})
        self.add(f"# Dreamer-SAC report: `{self.root.name or self.root}`")
        self.add("Generated by `dreamer-sac report` from the logs only (config.json, metrics.jsonl, train_summary.json, "
                 "eval_*.json, grid.json, bias.json). Intervals are 95% percentile-bootstrap intervals of the mean "
                 "over seeds (2000 resamples); a single seed shows its value alone. Paper numbers: "
                 "the paper's Sec. 4 (dreamer_sac/experiments/paper_numbers.py: training returns of the `paper` preset at 40k env "
                 "steps on a GPU, a reference column, not comparable with deterministic test returns).")
        bullets = [f"- **Preset:** {', '.join(f'`{p}`' for p in presets) or 'unknown'}"
                   + ("" if presets == ["paper"] else " (numbers are not expected to match the paper's unless the "
                                                      "preset is `paper`)"),
                   f"- **Machine:** {'; '.join(logs.machines) if logs.machines else 'not recorded in these logs'}"]
        grids = ", ".join(f"`{g.experiment}` in `{g.rel}` (seeds: {g.data.get('seeds')})" for g in logs.grids)
        bullets.append(f"- **Runs:** {len(logs.runs)}" + (f"; grids: {grids}" if grids else ""))
        if logs.biases:
            bullets.append(f"- **Model-bias analyses:** {', '.join(f'`{w}/bias.json`' for w, _ in logs.biases)}")
        self.add("\n".join(bullets))

    def runs_table(self) -> None:
        self.add("## Runs")
        if not self.logs.runs:
            self.skip("runs", "no run directory (a folder with config.json) under this directory")
            return
        rows = []
        for r in sorted(self.logs.runs, key=lambda r: (r.experiment or "", r.group, r.seed)):
            counters = (r.summary or {}).get("counters", {})
            steps_s = r.series("train/steps_per_s")[1]
            wall = counters.get("wall_time")
            rows.append([f"`{r.rel}`", r.group, r.algo, r.preset, r.seed, counters.get("step", r.final_step),
                         counters.get("updates", "—"), f"{wall / 60:.1f}" if wall is not None else "—",
                         f"{np.nanmean(steps_s):.1f}" if steps_s.size and np.isfinite(steps_s).any() else "—",
                         (r.summary or {}).get("stop_reason", "unfinished"), r.status or "—",
                         ", ".join(sorted(r.evals)) or "—"])
        self.add(_table(["Run", "Group", "Algo", "Preset", "Seed", "Env steps", "Updates", "Wall (min)", "Steps/s",
                         "Stop", "Grid status", "Evals"], rows))
        failed = [(g, k, v) for g in self.logs.grids for k, v in (g.data.get("runs") or {}).items() if v.get("status") == "failed"]
        lines = []
        for g, key, info in failed:
            last = (info.get("stderr_tail") or "").strip().splitlines()[-1:] or ["(no stderr)"]
            lines.append(f"- failed: `{g.rel}/{key}` in {info.get('failed_phase')} (rc {info.get('returncode')}): "
                         f"`{last[0][:200]}`")
        self.add("\n".join(lines))

    def training_curves(self) -> None:
        self.add("## Training curves (paper Fig. 3)")
        sets: List[Tuple[str, List[RunLog], Sequence[str], Dict[str, str]]] = []
        for g in self.logs.grids:
            runs = [r for r in self.logs.runs if r.experiment == g.experiment and r.path.is_relative_to(g.path)]
            if runs:
                sets.append((f"{g.experiment}", runs, g.cell_order, g.labels()))
        loose = [r for r in self.logs.runs if r.experiment is None]
        if loose:
            sets.append(("runs", loose, (), {}))
        drawn = False
        for name, runs, order, labels in sets:
            groups = grouped(runs, order)
            path = plot_training_curves(groups, self.fig_dir / f"training_{_slug(name)}.png",
                                        f"Training return ({name}), mean and 95% CI over seeds", labels)
            if path is not None:
                drawn = True
                self.figure(path, f"Training episode return vs env step ({name}); each seed smoothed over "
                                  f"{SMOOTH_EPISODES} episodes; dotted lines: the paper's final returns")
            if len(groups) > 1:  # the same curves at equal wall time (the cpu presets' fair comparison)
                wall = plot_training_curves(groups, self.fig_dir / f"training_{_slug(name)}_wall.png",
                                            f"Training return vs wall time ({name})", labels, x="wall")
                if wall is not None:
                    self.figure(wall, f"The same runs against training wall time ({name}), for the comparison "
                                      "at equal wall time on this machine")
        if not drawn:
            self.skip("training curves", f"no `{RETURN_KEY}` in any metrics.jsonl")
            return
        rows = []
        for name, runs, order, labels in sets:
            for group, gruns in grouped(runs, order).items():
                late = [r.late_mean(RETURN_KEY, 0.1) for r in gruns]
                test = [r.final_return("test") for r in gruns]
                key = _paper_algo(group, gruns)
                rows.append([group, len(gruns), fmt_ci(*_ci_of(late)), fmt_ci(*_ci_of(test)),
                             _paper_cell(paper.FINAL_RETURN.get(key) if key else None, 1)])
        self.add("Final return: training episodes of the last 10% of steps, and the final deterministic evaluation "
                 "on the test scenarios, beside the paper's final returns (Sec. 4.2).")
        self.add(_table(["Group", "Seeds", "Train return (last 10%)", "Test return", "Paper"], rows))

    def evaluations(self) -> None:
        self.add("## Evaluation")
        sets = sorted({s for r in self.logs.runs for s in r.evals})
        if not sets:
            self.skip("evaluation", "no eval_*.json (run `dreamer-sac eval RUN --scenarios test`)")
            return
        for scenarios in sets:
            runs = [r for r in self.logs.runs if scenarios in r.evals]
            rows = []
            for group, gruns in grouped(runs, self._order()).items():
                episodes = int(np.nansum(_eval_values(gruns, scenarios, "episodes")))
                rows.append([group, len(gruns), episodes] + [fmt_ci(*_ci_of(_eval_values(gruns, scenarios, k)), d)
                                                             for k, _title, d in EVAL_COLUMNS])
            first = runs[0].evals[scenarios]
            shown = first.get("scenarios") or scenarios  # the file label (eval_test_best) names more than the set
            kinds = sorted({str(r.evals[scenarios].get("checkpoint_kind", "latest")) for r in runs})
            about = ["sampled policy" if first.get("policy") == "stochastic" else "deterministic policy",
                     " / ".join(CHECKPOINT_KINDS.get(k, k) for k in kinds)]
            if shown != scenarios:
                about.append(f"file `eval_{scenarios}.json`")
            self.add(f"### `{shown}` scenarios ({'; '.join(about)})")
            task = next((r.evals[scenarios].get("task") for r in runs if r.evals[scenarios].get("task")), None)
            if task:
                self.add(f"Road `{task.get('map')}`, map seeds {task['seeds'][0]}-{task['seeds'][1]}, traffic density "
                         f"{task.get('traffic_density')}, horizon {task.get('horizon')}"
                         + (f", MetaDrive options `{json.dumps(task['metadrive'])}`" if task.get("metadrive") else "")
                         + (f" (overrides: `{' '.join(task['overrides'])}`)" if task.get("overrides") else "") + ".")
            self.add(_table(["Group", "Seeds", "Episodes"] + [t for _k, t, _d in EVAL_COLUMNS], rows))
            ends = [(group, gruns) for group, gruns in grouped(runs, self._order()).items()
                    if any("end_time_out" in r.evals[scenarios]["summary"] for r in gruns)]
            if ends:
                self.add("How the episodes ended (share of episodes, mean over seeds):")
                self.add(_table(["Group"] + [k.replace("_", " ") for k in END_STATES],
                                [[group] + [f"{100 * np.nanmean(_eval_values(gruns, scenarios, f'end_{k}')):.0f}%"
                                            for k in END_STATES] for group, gruns in ends]))

    def table2(self) -> None:
        self.add("## Table 2: generalization on the long road (`long` scenarios)")
        runs = [r for r in self.logs.runs if "long" in r.evals]
        if not runs:
            self.skip("Table 2", "no eval_long.json (run `dreamer-sac experiment compare`)")
            return
        header = ["Method", "Seeds"]
        for _key, title in paper.TABLE2_METRICS.items():
            header += [title, "paper"]
        rows = []
        for group, gruns in grouped(runs, self._order()).items():
            key = _paper_algo(group, gruns)
            row = [group, len(gruns)]
            for metric in paper.TABLE2_METRICS:
                digits = 2 if metric.endswith("per_km") else 1
                row.append(fmt_ci(*_ci_of(_eval_values(gruns, "long", metric)), digits))
                row.append(_paper_cell(paper.TABLE2.get(key, {}).get(metric) if key else None, digits))
            rows.append(row)
        self.add(_table(header, rows))

    def horizon(self) -> None:
        self.add("## Effect of the rollout horizon (paper Figs. 4 and 5)")
        runs = self.logs.of_experiment("horizon")
        if not runs:  # runs outside a grid: the default Dreamer-SAC config at several horizons
            runs = [r for r in self.logs.runs if r.experiment is None and r.algo == "dreamer-sac" and _is_default_mix(r)]
            if len({r.horizon for r in runs}) < 2:
                runs = []
        if not runs:
            self.skip("horizon", "no horizon grid (run `dreamer-sac experiment horizon`)")
            return
        by_h: Dict[int, List[RunLog]] = {}
        for r in runs:
            if r.horizon is not None:
                by_h.setdefault(int(r.horizon), []).append(r)
        rows = []
        for h in sorted(by_h):
            hr = by_h[h]
            row = {"horizon": h, "seeds": len(hr), "return": _ci_of([r.final_return("test") for r in hr])}
            for key, metric in STAT_KEYS.items():
                row[key] = _ci_of([r.late_mean(metric) for r in hr])
            rows.append(row)
        self.figure(plot_horizon(rows, self.fig_dir / "horizon_return.png"),
                    "Final test return vs rollout horizon H (mean, 95% CI over seeds); crosses: the paper's quoted values")
        self.figure(plot_horizon_stats(rows, self.fig_dir / "horizon_stats.png"),
                    f"Q-value mean, Q-value std and world-model loss vs H, averaged over the last "
                    f"{int(100 * LAST_FRACTION)}% of training")
        table = [[r["horizon"], r["seeds"], fmt_ci(*r["return"]),
                  _paper_cell(paper.HORIZON_RETURN.get(r["horizon"]), 1),
                  fmt_ci(*r["q_mean"], 2), fmt_ci(*r["q_std"], 2), fmt_ci(*r["wm_loss"], 1)] for r in rows]
        self.add(_table(["H", "Seeds", "Test return", "Paper", "Q mean", "Q std", "WM loss"], table))

    def adaptive_horizon(self) -> None:
        """Runs with dreamer_sac.horizon_mode=adaptive (docs/adaptive_horizon.md): the effective
        horizon over training, per group, and its mean and early-cut share."""
        key, cut = "train/imagine/effective_horizon_mean", "train/imagine/cut_early_share"
        runs = [r for r in self.logs.runs if np.isfinite(r.series(key)[1]).any()]
        if not runs:
            return  # a switch beyond the paper: no section (and no skip note) without such runs
        self.add("## Adaptive imagination horizon (beyond the paper)")
        groups = grouped(runs, self._order())
        path = plot_training_curves(groups, self.fig_dir / "adaptive_horizon.png",
                                    "Effective imagination horizon, mean and 95% CI over seeds", key=key,
                                    ylabel="mean effective horizon", window=1)
        self.figure(path, "Mean effective horizon of the imagined rollouts against env steps "
                          "(dreamer_sac.horizon_mode=adaptive; one logged value per log_every env steps)")
        rows = [[group, len(g), fmt_ci(*_ci_of([float(np.nanmean(r.series(key)[1])) for r in g]), 2),
                 fmt_ci(*_ci_of([float(np.nanmean(r.series(cut)[1])) for r in g]), 2)] for group, g in groups.items()]
        self.add(_table(["Group", "Seeds", "Effective horizon (run mean)", "Share cut early"], rows))

    def table3(self) -> None:
        self.add("## Table 3: ablations")
        runs = self.logs.of_experiment("ablation")
        if not runs:
            self.skip("Table 3", "no ablation grid (run `dreamer-sac experiment ablation`)")
            return
        rows = []
        for row_id, spec in paper.TABLE3.items():
            gruns = [r for r in runs if r.group.split("/")[-1] == row_id]
            ours = fmt_ci(*_ci_of([r.final_return("test") for r in gruns])) if gruns else "not run"
            rows.append([row_id, spec["horizon"], "yes" if spec["use_real"] else "no", " + ".join(spec["grad_heads"]),
                         spec["td_target"], spec["latent"], len(gruns), ours, _paper_cell(spec["return"], 1)])
        self.add(_table(["ID", "H", "Real data", "Gradient heads", "TD target", "Latent", "Seeds", "Return (test)",
                         "Paper"], rows))

    def bias(self) -> None:
        self.add("## Model bias in rollouts (paper Fig. 6)")
        if not self.logs.biases:
            self.skip("model bias", "no bias.json (run `dreamer-sac experiment bias --run RUN --out DIR`)")
            return
        for i, (where, b) in enumerate(self.logs.biases):
            suffix = "" if len(self.logs.biases) == 1 else f"_{_slug(where)}"
            self.add(f"From `{where}/bias.json`: {b.get('algo', '?')} run `{b.get('run', '?')}` (step {b.get('step', '?')}), "
                     f"{b.get('num_trajectories')} replay trajectories, context {b.get('context')}, "
                     f"{'sampled' if b.get('sample') else 'mode'} latents, exactly the recorded actions.")
            curves, hist = plot_bias(b, self.fig_dir, suffix)
            self.figure(curves, "Cosine similarity of real vs predicted latents, and reward MAE, vs rollout depth "
                                "(bands: ±1 std over trajectories); crosses: the paper's quoted values")
            self.figure(hist, "Real vs predicted reward distributions per depth (log counts)")
            rows = []
            for d in b["depth"]:
                rows.append([d, _num(b["cosine_deter"][d], 3), _num(b["cosine_feature"][d], 3),
                             _paper_cell(paper.BIAS["cosine_deter"].get(d), 3), _num(b["reward_mae"][d], 3),
                             _paper_cell(paper.BIAS["reward_mae"].get(d), 3), _num(b["reward_real_std"][d], 3),
                             _num(b["reward_pred_std"][d], 3)])
            self.add(_table(["Depth", "cos(h)", "cos(feature)", "paper cos", "Reward MAE", "paper MAE",
                             "std r_real", "std r_pred"], rows))
            self.add("Depth 0 is the start state itself. The RSSM's h_{t+1} = f(h_t, z_t, a_t) is shared by prior "
                     "and posterior, so cos(h) is 1 at depth 1 as well; the paper's first-step value is best "
                     "compared with cos(feature).")

    def gifs(self) -> None:
        self.add("## Driving videos and world-model imagination")
        runs = [r for r in self.logs.runs if r.gifs or r.imaginations]
        if not runs:
            self.skip("videos", "no eval_*.gif or imagine_*.gif (made by `dreamer-sac eval RUN --video` and "
                                "`dreamer-sac imagine RUN`)")
            return
        for r in runs:
            cells, heads = [], []
            for g in r.gifs:
                rel = g.relative_to(self.root).as_posix()
                heads.append(f"driving, `{g.stem[len('eval_'):]}` scenarios (first episode)")
                cells.append(f"![{r.group} seed {r.seed} driving]({rel})<br>[{rel}]({rel})")
            for g in r.imaginations:
                rel = g.relative_to(self.root).as_posix()
                meta = _read_json(g.with_suffix(".json")) or {}
                what = (f"context {meta.get('context')}, {meta.get('horizon')} open-loop steps, "
                        f"|r_pred - r_real| {meta.get('reward_mae', float('nan')):.3f}/step") if meta else "open loop"
                heads.append(f"imagination, `{RunDir.eval_label(g)}` ({what})")
                cells.append(f"![{r.group} seed {r.seed} imagination]({rel})<br>[{rel}]({rel})")
            self.add(f"{r.group} seed {r.seed}:")
            self.add(_table(heads, [cells]))
        if any(r.imaginations for r in runs):
            self.add("Imagination: real top-down frames (top) above the world model's (bottom) from the same start; "
                     "the first frames are the filtered context (posterior reconstructions), then the model "
                     "rolls forward open loop under the real actions without seeing another observation. "
                     "Beneath: real vs predicted reward per open-loop step.")

    def _order(self) -> List[str]:
        order: List[str] = []
        for g in self.logs.grids:
            order += g.cell_order
        return order

    def claims(self) -> None:
        """The paper's claims first, with verdicts, when the logs hold a reproduction grid or a bias analysis."""
        from dreamer_sac.experiments.claims import CLAIMS_FILE, claims_markdown, evaluate_claims

        if not (any(r.experiment in ("compare", "horizon", "ablation") for r in self.logs.runs) or self.logs.biases):
            return
        self.claim_results = evaluate_claims(self.logs)
        self.add("## The paper's claims")
        self.add(claims_markdown(self.claim_results))
        self.add(f"Machine-readable: [{CLAIMS_FILE}]({CLAIMS_FILE}).")
        if (self.root / "README.md").is_file():  # the results' own text: what was observed where a claim fails
            self.add("What we observed where a claim is not reproduced, and what we think explains it: "
                     "[README.md](README.md).")

    def render(self) -> str:
        self.header()
        for section in (self.claims, self.runs_table, self.training_curves, self.evaluations, self.table2, self.horizon,
                        self.adaptive_horizon, self.table3, self.bias, self.gifs):
            section()
        if self.skipped:
            self.add(f"_Sections without logs here: {', '.join(self.skipped)}._")
        return "\n\n".join(p for p in self.parts if p) + "\n"


def _is_default_mix(r: RunLog) -> bool:
    ds, wm = r.config.get("dreamer_sac") or {}, r.config.get("world_model") or {}
    return (ds.get("use_real", True) and ds.get("td_target", "nstep") == "nstep" and wm.get("latent", "discrete") == "discrete"
            and len(wm.get("grad_heads", ("decoder", "reward", "cont"))) == 3 and r.horizon is not None)


def _num(v: Optional[float], digits: int) -> str:
    return "n/a" if v is None or not math.isfinite(v) else f"{v:.{digits}f}"


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", text).strip("_") or "root"


def write_report(directory) -> Tuple[Path, List[Path]]:
    """Write ``DIR/report.md`` and its figures; returns (report path, figure paths)."""
    root = Path(directory)
    if not root.is_dir():
        from dreamer_sac.config import ConfigError

        raise ConfigError(f"{root} is not a directory")
    report = Report(collect(root))
    text = report.render()
    path = root / REPORT_FILE
    if report.claim_results is not None:
        from dreamer_sac.experiments.claims import CLAIMS_FILE
        from dreamer_sac.utils.atomic import atomic_write_json

        atomic_write_json(root / CLAIMS_FILE, report.claim_results)
    atomic_write_text(path, text)
    return path, report.figures


def main(args) -> int:
    path, figures = write_report(args.dir)
    print(f"wrote {path} ({len(figures)} figures under {path.parent / FIGURE_DIR})")
    return 0
