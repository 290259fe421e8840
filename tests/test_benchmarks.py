"""The issue-8 benchmark scripts still run and count what they claim (tiny sizes; timings not checked)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BENCH = ROOT / "benchmarks"


def run_iteration(tmp_path, *extra):
    out = tmp_path / "it.json"
    cmd = [sys.executable, str(BENCH / "iteration.py"), "--preset", "debug", "--image-size", "16", "--batch", "2",
           "--seq", "4", "--horizon", "2", "--threads", "1", "--rounds", "1", "--iters", "1", "--warmup", "0",
           "--out", str(out), *extra]
    subprocess.run(cmd, cwd=ROOT, check=True, capture_output=True, text=True, timeout=300)
    return json.loads(out.read_text())


@pytest.mark.slow
def test_iteration_benchmark_ab_counts_rows_and_phases(tmp_path):
    d = run_iteration(tmp_path, "--ab", "cat_critic", "--channels", "3")
    ours, base = d["sides"]["ours"], d["sides"]["baseline"]
    assert ours["info"]["image_shape"] == [3, 16, 16]  # --channels 3: SheepRL's RGB-sized image
    assert base["info"]["variants"] == ["cat_critic"] and ours["info"]["variants"] == []
    for side in (ours, base):
        assert side["full"]["n"] == 1
        for phase in ("world_model", "imagination", "critic", "actor"):
            assert side[phase]["median"] > 0
        # the phases are parts of the iteration
        parts = sum(side[p]["median"] for p in ("sample", "world_model", "real_targets", "imagination", "critic", "actor"))
        assert parts <= side["full"]["median"] * 1.01
    assert d["ratios"]["ours_over_baseline_median"] == pytest.approx(ours["full"]["median"] / base["full"]["median"])


@pytest.mark.slow
def test_iteration_benchmark_ab_set_gives_the_baseline_side_its_own_config(tmp_path):
    """--ab-set: two configs of the same code alternate in one run (issue 12: a decoder-size knob
    priced against the preset); only the baseline side gets the override."""
    d = run_iteration(tmp_path, "--ab-set", "world_model.decoder_depth=2")
    ours, base = d["sides"]["ours"], d["sides"]["baseline"]
    assert d["ab_set"] == ["world_model.decoder_depth=2"]
    assert "world_model.decoder_depth=2" in base["info"]["sets"]
    assert not any(s.startswith("world_model.decoder_depth") for s in ours["info"]["sets"])
    # the debug preset's decoder mirrors cnn_depth 4; at depth 2 it has fewer parameters
    assert base["info"]["params"]["world_model"] < ours["info"]["params"]["world_model"]
    assert base["info"]["params"]["sac"] == ours["info"]["params"]["sac"]
    assert d["ratios"]["ours_over_baseline_median"] == pytest.approx(ours["full"]["median"] / base["full"]["median"])


def test_iteration_benchmark_rejects_a_bad_ab_set_before_starting_workers(capsys):
    sys.path.insert(0, str(BENCH))
    import iteration

    with pytest.raises(SystemExit) as e:
        iteration.main(["--preset", "debug", "--ab-set", "world_model.no_such_key=1"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "--ab-set world_model.no_such_key=1" in err and "no_such_key" in err.split("--ab-set", 1)[1]
    with pytest.raises(SystemExit):
        iteration.main(["--preset", "debug", "--scaling", "--ab-set", "world_model.decoder_depth=2"])
    assert "--ab-set: only for the A/B comparison, not with --scaling" in capsys.readouterr().err


@pytest.mark.slow
def test_wm_components_times_the_update_and_prices_encoder_and_decoder(tmp_path):
    """Issue 12, cause 4: benchmarks/wm_components.py times the world-model update, the image
    encoder and the image decoder at a preset's sizes (here debug at 16x16) and counts their
    parameters; the decoder part sends a gradient into its input feature as the update does."""
    sys.path.insert(0, str(BENCH))
    import wm_components

    out = tmp_path / "wm.json"
    assert wm_components.main(["--preset", "debug", "--set", "env.image_size=16", "--threads", "1", "--rounds", "2",
                               "--iters", "1", "--warmup", "0", "--out", str(out)]) == 0
    d = json.loads(out.read_text())
    assert set(d["parts"]) == {"world_model", "image_encoder", "image_decoder"}
    for part in d["parts"].values():
        assert part["n"] == 2 and 0 < part["min"] <= part["median"] <= part["max"]
    assert d["parts"]["world_model"]["share"] == 1.0
    assert d["image_shape"][-2:] == [16, 16] and d["rows"] == d["batch"] * d["seq"]
    parts, info, (wm, feature) = wm_components.build("debug", ["env.image_size=16"], 1)
    assert info["decoder_params"] == sum(p.numel() for p in wm.image_decoder.parameters()) > 0
    assert info["encoder_params"] == sum(p.numel() for p in wm.image_encoder.parameters()) > 0
    parts["image_decoder"]()
    assert feature.grad is not None and feature.grad.abs().sum() > 0
    assert all(p.grad is not None for p in wm.image_decoder.parameters())
    with pytest.raises(SystemExit, match="--iters 0: must be >= 1"):
        wm_components.main(["--preset", "debug", "--iters", "0"])


def test_scaling_benchmark_imagined_rows_are_b_t_h(tmp_path):
    d = run_iteration(tmp_path, "--scaling", "--horizons", "0", "2", "3", "--batches", "2", "3")
    rows = {(r["horizon"], r["batch"]): r for r in d["rows"]}
    for (h, b), r in rows.items():
        assert r["rows_imagined"] == b * 4 * h  # every posterior state of the B x T batch starts an H-step rollout
    assert rows[(2, 2)]["rel_time"] == pytest.approx(1.0)


def test_summarize_renders_the_committed_results():
    sys.path.insert(0, str(BENCH))
    try:
        import summarize
    finally:
        sys.path.remove(str(BENCH))
    text = summarize.render()
    d = json.loads((BENCH / "results" / "iteration_64_rgb.json").read_text())
    want = f"**{d['ratios']['ours_over_sheeprl_world_model']:.2f}** | **{d['ratios']['ours_over_sheeprl_full']:.2f}**"
    assert want in text  # the table shows the JSON's numbers, not hand-typed ones
    for heading in ("Target 1", "Target 2", "Target 3", "Target 4"):
        assert heading in text


def two_episode_replay():
    """Replay columns of two hand-made episodes: A = rows 0-2 + final row 3, a vehicle crash on
    row 2 (terminal penalty, a LiDAR hit 3 m away); B = rows 4-6 + final row 7, off the road on
    row 6 (terminal penalty, no hit); 40 km/h throughout."""
    import numpy as np

    n = 8
    vector = np.ones((n, 125), np.float32)
    vector[:, 120] = 0.5  # 40 km/h
    vector[2, 30] = 3.0 / 50.0  # a hit 3 m away on the crash row
    r_term = np.zeros(n, np.float32)
    r_term[[2, 6]] = -40.0
    terminated = np.zeros(n, np.float32)
    terminated[[2, 6]] = 1.0
    is_first = np.zeros(n, np.float32)
    is_first[[0, 4]] = 1.0
    is_last = np.zeros(n, np.float32)
    is_last[[3, 7]] = 1.0
    return {"vector": vector, "r_term": r_term, "terminated": terminated, "is_first": is_first, "is_last": is_last}


def test_crash_data_counts_vehicle_crash_rows_by_lidar_hit(tmp_path):
    """lab/why-it-crashes/crash_data.py replay: a terminal penalty row with a LiDAR hit within 6 m is a
    vehicle crash, one without is a departure; hand-made replay of two episodes."""
    import numpy as np

    rows = two_episode_replay()
    n = len(rows["vector"])
    (tmp_path / "replay").mkdir()
    np.savez(tmp_path / "replay" / "chunk_000000_x.npz", **rows)
    out = subprocess.run([sys.executable, str(BENCH / "crash_data.py"), "replay", str(tmp_path)], cwd=ROOT,
                         check=True, capture_output=True, text=True, timeout=120).stdout
    d = json.loads(out)
    assert d["rows"] == n
    first = d["windows"][0]
    assert first["env_steps"] == [0, 6] and first["penalty_rows"] == 2 and first["vehicle_crash_rows"] == 1
    assert first["speed_kmh_at_vehicle_crashes"] == [40.0]
    assert d["speed_kmh_percentiles"]["50"] == 40.0


def test_crash_probe_labels_and_auc_hand_computed():
    """lab/why-it-crashes/crash_probe.py: the vehicle-crash label (terminal penalty with a LiDAR hit within
    6 m), the crash-within-k label stays inside its episode, and the Mann-Whitney AUC with ties."""
    import numpy as np

    sys.path.insert(0, str(BENCH))
    import crash_probe

    lab = crash_probe.labels(two_episode_replay(), within=3)
    assert lab["valid"].tolist() == [1, 1, 1, 0, 1, 1, 1, 0]
    assert lab["crash"].tolist() == [0, 0, 1, 0, 0, 0, 0, 0]
    assert lab["crash_within_3"].tolist() == [1, 1, 1, 0, 0, 0, 0, 0]
    # positives 0.9, 0.5 against negatives 0.1, 0.5, 0.2: 0.9 wins 3 pairs, 0.5 wins 2 and ties 1 -> 5.5 / 6
    y = np.array([1, 1, 0, 0, 0], bool)
    assert crash_probe.auc(np.array([0.9, 0.5, 0.1, 0.5, 0.2]), y) == (3 + 2 + 0.5) / 6
    assert crash_probe.auc(np.array([1.0, 2.0, 3.0, 4.0, 5.0]), y) == 0.0
    assert crash_probe.auc(np.array([1.0, 2.0]), np.array([1, 1], bool)) is None


def test_timeouts_end_stats_finds_a_stop_far_from_the_end():
    """lab/why-the-car-stands/timeouts.py end_stats: the decision after which the car never went above 2 km/h
    again, also where it never came near the final lane's end (the 60-minute checkpoint's stops
    12-25 m short); the near-end fields stay None then."""
    sys.path.insert(0, str(BENCH))
    import timeouts

    speeds = [10.0, 10.0, 1.0, 0.5, 3.0, 1.0, 0.2, 0.1]
    keys = ("route_completion", "route_remaining_m", "on_final_road", "lane", "long_on_lane", "lane_length",
            "lidar_front_min_m", "lidar_min_m", "traffic_ahead_m", "traffic_nearest_m", "road_pixels_ahead",
            "lat_on_final_lane", "arrive_lat_ok", "arrive_long_ok")
    steps = [{"t": t, "speed_kmh": v, "throttle": 0.0, "dist_to_end_m": None, **{k: 0 for k in keys}}
             for t, v in enumerate(speeds)]
    steps[5]["route_remaining_m"] = 20.0
    ep = {"route_length_m": 300.0, "distance_m": 280.0, "length": len(steps) - 1}
    st = timeouts.end_stats(ep, steps)
    assert st["stopped_anywhere"]["t"] == 5 and st["stopped_anywhere"]["route_remaining_m"] == 20.0
    assert st["t_stopped_for_good"] is None and st["t_within_10m"] is None


def test_critic_refit_updates_sac_and_leaves_the_world_model_alone(tmp_path):
    """lab/why-the-car-stands/critic_refit.py refit: K SAC updates on rows built as in training, the world
    model frozen (its parameters bit-identical), the critic and actor changed; one log row per
    log_every updates."""
    import torch
    from fake_runs import make_untrained_run

    sys.path.insert(0, str(BENCH))
    import critic_refit

    import dreamer_sac
    from dreamer_sac.replay import SequenceReplay

    run = dreamer_sac.load(make_untrained_run(tmp_path / "run"), device="cpu")
    agent = run.agent
    wm = agent.world_model
    from helpers import random_sequence_batch

    replay = SequenceReplay(200, wm.image_shape, wm.vector_dim, wm.action_dim, seed=0)
    batch = random_sequence_batch(1, 200, wm.image_shape, wm.vector_dim, wm.action_dim, seed=0)
    replay.add_batch(**{k: v[0].numpy() for k, v in batch.as_dict().items()})
    wm_before = [p.detach().clone() for p in wm.parameters()]
    critic_before = [p.detach().clone() for p in agent.sac.critic.parameters()]
    log = critic_refit.refit(agent, replay, 4, log_every=2)
    assert [r["update"] for r in log] == [2, 4]
    assert all(torch.equal(a, b) for a, b in zip(wm_before, wm.parameters()))
    assert any(not torch.equal(a, b) for a, b in zip(critic_before, agent.sac.critic.parameters()))
    # --horizon: the rows the refit builds then have (B * T - masked starts) * H imagined transitions
    from dreamer_sac.agents.dreamer_sac import build_sac_rows

    assert critic_refit.configure(agent, horizon=2) == (agent.sac.cfg.tau, 2, 1)
    sample = replay.sample(agent.batch_size, agent.seq_len, agent.device)
    with torch.no_grad():
        post, _ = wm.observe(sample.image, sample.vector, sample.action, sample.is_first)
    rows = build_sac_rows(agent, post, sample)
    assert rows.n_imagined == (agent.batch_size * agent.seq_len - rows.n_starts_masked) * 2
    assert critic_refit.configure(agent, tau=0.02)[0] == 0.02
    with pytest.raises(SystemExit, match=r"--tau 1.5: sac.tau=1.5"):
        critic_refit.configure(agent, tau=1.5)
    with pytest.raises(SystemExit, match="--horizon 0"):
        critic_refit.configure(agent, horizon=0)
    assert critic_refit.configure(agent, real_nstep=3)[2] == 3
    with pytest.raises(SystemExit, match="--real-nstep 0: dreamer_sac.real_nstep=0"):
        critic_refit.configure(agent, real_nstep=0)


def test_env_overlap_rate_counts_only_steps_past_prefill():
    """benchmarks/env_overlap.py: the rate is (last step - first step >= prefill + 250) / their wall
    time, hand-computed; prefill lines and eval lines do not count; the phase times are medians."""
    sys.path.insert(0, str(BENCH))
    import env_overlap

    lines = [{"step": 500, "time": 0.0, "train/steps_per_s": 100.0, "train/time/act": 9.0},   # prefill
             {"step": 1250, "time": 10.0, "train/steps_per_s": 10.0, "train/time/act": 0.004},
             {"step": 1300, "time": 11.0, "eval/return_mean": 5.0},
             {"step": 1500, "time": 35.0, "train/steps_per_s": 10.0, "train/time/act": 0.002},
             {"step": 1750, "time": 60.0, "train/steps_per_s": 10.0, "train/time/act": 0.003}]
    r = env_overlap.post_prefill_rate(lines, prefill=1000)
    assert r["env_steps_per_s"] == (1750 - 1250) / (60.0 - 10.0) and r["lines"] == 3
    assert r["time/act"] == 0.003
    with pytest.raises(ValueError, match="run longer"):
        env_overlap.post_prefill_rate(lines[:2], prefill=1000)
    assert env_overlap.parse_side("serial:train.overlap_env=false,train.threads=2") == \
        ("serial", ["train.overlap_env=false", "train.threads=2"])


def test_paired_screen_pairs_finals_by_seed_and_reproduces_the_committed_656f55c_summary():
    """The 656f55c screen's committed numbers come out of paired_screen.py from the committed run files,
    and the paired difference is the hand-computed mean of the per-seed differences."""
    sys.path.insert(0, str(BENCH))
    try:
        import paired_screen
    finally:
        sys.path.remove(str(BENCH))
    learning = BENCH / "results" / "learning_cpu"
    out = paired_screen.summarize(learning / "final_656f55c_runs", "656f55c", "x")
    p = out["paired"]
    assert p["seeds"] == [1, 2]
    assert p["new_return"] == pytest.approx([244.03, 233.61], abs=0.01)  # the runs' 50-episode evaluations
    assert p["old_return"] == pytest.approx([207.76, 287.94], abs=0.01)  # final/ (276d1e1), same seeds
    assert p["return_difference_mean"] == pytest.approx(((244.03 - 207.76) + (233.61 - 287.94)) / 2, abs=0.01)
    lo, hi = p["return_difference_bootstrap95"]
    assert lo == pytest.approx(233.61 - 287.94, abs=0.01) and hi == pytest.approx(244.03 - 207.76, abs=0.01)
    committed = json.loads((learning / "final_656f55c" / "summary.json").read_text())
    assert committed["paired"] == p
    text = paired_screen.render(out, "T", "n")
    assert "| 1 | 656f55c 44,184 | 244.0 ± 75.2 | 0% |" in text and "| 1 | 276d1e1 30,000 (reference) |" in text


def test_posthoc_selection_validates_the_trainers_steps_and_picks_with_its_rule(tmp_path, monkeypatch):
    """lab/model-selection/posthoc_selection.py replays train.val_every on saved checkpoints: the candidate
    steps are the trainer's (multiples of val_every from val_from on, plus the final), the pick is
    Selection's, and the paired summary is the hand-computed mean of best − final."""
    sys.path.insert(0, str(BENCH))
    try:
        import posthoc_selection as ps
    finally:
        sys.path.remove(str(BENCH))
    assert ps.candidates([1500, 3000, 4500, 6000, 7000], 3000, 3000) == [3000, 6000, 7000]
    assert ps.candidates([1500, 3000], 4500, 3000) == [3000], "with nothing due, the final checkpoint alone"
    assert ps.candidates([], 0, 10) == []
    val = {3000: 10.0, 6000: 30.0, 7000: 20.0}
    test = {3000: 100.0, 6000: 250.0, 7000: 150.0}

    def fake_eval(run, step, scenarios, episodes, cache):
        ret = (val if scenarios == "val" else test)[step]
        return {"return_mean": ret, "success_rate": ret / 1000, "end_time_out": 0.0, "episodes": episodes}

    monkeypatch.setattr(ps, "evaluate", fake_eval)
    monkeypatch.setattr(ps, "list_checkpoints", lambda d: [(s, None) for s in (1500, 3000, 4500, 6000, 7000)])
    run = tmp_path / "screen" / "dreamer-sac_s4"
    run.mkdir(parents=True)
    (run / "config.json").write_text(json.dumps({"seed": 4}))
    args = ps.argparse.Namespace(start=3000, every=3000, val_episodes=20, test_episodes=50, cache=tmp_path)
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(1) as pool:
        row = ps.select_run(run, args, pool)
    assert row["seed"] == 4 and row["best_step"] == 6000 and row["final_step"] == 7000
    assert [e["step"] for e in row["selection"]["history"]] == [3000, 6000, 7000]
    assert row["best_test"]["return_mean"] == 250.0 and row["final_test"]["return_mean"] == 150.0
    other = dict(row, best_test={"return_mean": 200.0, "success_rate": 0.2},
                 final_test={"return_mean": 220.0, "success_rate": 0.4})
    s = ps.summarize([row, other])
    assert s["return_mean"]["best_minus_final"]["mean"] == pytest.approx(((250 - 150) + (200 - 220)) / 2)
    assert s["return_mean"]["best"]["mean"] == pytest.approx(225.0)
    assert s["success_rate"]["best_minus_final"]["low"] == pytest.approx(-0.2)
    doc = {"commit": "c", "val_episodes": 20, "from": 3000, "every": 3000, "test_episodes": 50, "command": "x",
           "runs": [row], "summary": ps.summarize([row])}
    assert "| screen/dreamer-sac_s4 | 4 | 3k: 10/1%, 6k: 30/3%, 7k: 20/2% | 6,000 | **250.0**, 25%, 0% |" in ps.markdown(doc)


DEVICE_CHECK = BENCH / "device_check.sh"


def test_device_check_names_a_bad_mode_and_a_missing_out():
    r = subprocess.run(["bash", str(DEVICE_CHECK), "bogus"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "unknown mode 'bogus'" in r.stderr
    env = {k: v for k, v in os.environ.items() if k != "OUT"}
    r = subprocess.run(["bash", str(DEVICE_CHECK), "run"], env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode != 0 and "set OUT" in r.stderr


@pytest.mark.slow
def test_device_check_smoke_on_cpu_writes_what_it_promises(tmp_path):
    """The prepared GPU check, at toy sizes on the CPU: the three JSON files and the log, and the
    training rates are the run's own counters."""
    out = tmp_path / "out"
    env = dict(os.environ, DEVICE="cpu", SMOKE="1", OUT=str(out), PY=sys.executable)
    r = subprocess.run(["bash", str(DEVICE_CHECK), "run"], env=env, capture_output=True, text=True, timeout=900)
    log = (out / "log.txt").read_text() if (out / "log.txt").exists() else ""
    assert r.returncode == 0, r.stdout + r.stderr + log[-4000:]
    assert sorted(p.name for p in out.iterdir()) == ["device.json", "log.txt", "precision.json", "train.json"]
    dev = json.loads((out / "device.json").read_text())
    assert dev["device"] == "cpu" and dev["precision_auto"] in ("fp32", "bf16")
    prec = json.loads((out / "precision.json").read_text())
    (entry,) = prec["sizes"].values()
    for p in ("fp32", "bf16"):
        assert entry["sides"][p]["world_model"]["median"] > 0
    train = json.loads((out / "train.json").read_text())
    assert sorted(train) == ["train_bf16", "train_fp32"]
    for p in ("bf16", "fp32"):
        run = train[f"train_{p}"]
        c = run["counters"]
        assert run["precision"] == p and c["step"] > 0
        assert run["env_steps_per_s"] == pytest.approx(c["step"] / c["wall_time"])
        assert run["time_per_phase_s"]  # the trainer's phase timers reached the summary


def _fake_run(root: Path, seed: int, ret: float, arrivals: float, crashes: float, *, step: int = 3000,
              live: bool = True, precision: str = "fp32", image_losses=(1.0, 2.0, 4.0)) -> Path:
    """A run directory as learning.py leaves it (``live``) or as it is committed: a test evaluation of
    the checkpoint at ``step`` and metrics whose last three log records before ``step`` carry wm losses."""
    run = root / f"{precision}_s{seed}"
    run.mkdir(parents=True)
    ev = {"step": step, "seed": seed, "summary": {"episodes": 50.0, "return_mean": ret, "return_std": 1.0,
                                                  "success_rate": arrivals, "end_crash_vehicle": crashes,
                                                  "end_out_of_road": 0.0, "end_time_out": 0.0,
                                                  "route_completion_mean": 0.5, "avg_speed_kmh": 20.0}}
    if live:
        (run / "evals" / f"ckpt_{step:09d}").mkdir(parents=True)
        (run / "evals" / f"ckpt_{step:09d}" / "eval_test.json").write_text(json.dumps(ev))
    else:
        (run / f"eval_test_ckpt_{step:09d}.json").write_text(json.dumps(ev))
    (run / "run_info.json").write_text(json.dumps({"precision": precision, "machine": "m"}))
    records = [{"step": 1000, "train/wall_time": 60.0, "train/wm/image_loss": 99.0},  # outside the window
               *({"step": s, "train/wall_time": 60.0 * (i + 2), "train/wm/image_loss": v, "train/wm/total_loss": v + 1,
                  "train/time/world_model": 0.1 * (i + 1)}
                 for i, (s, v) in enumerate(zip((2000, 2500, 3000), image_losses))),
               {"step": 3500, "train/wall_time": 999.0, "train/wm/image_loss": 99.0}]  # after the step
    text = "\n".join(json.dumps(r) for r in records) + "\n"
    if live:
        (run / "metrics.jsonl").write_text(text)
    else:
        import gzip
        with gzip.open(run / "metrics.jsonl.gz", "wt") as f:
            f.write(text)
    return run


def test_checkpoint_screen_compares_arms_at_one_step_with_hand_computed_means_and_rule(tmp_path):
    """benchmarks/checkpoint_screen.py (issue 15's parity screen): per-run numbers at the checkpoint,
    wm losses averaged over (step - window, step], wall minutes at the step, arm means, the difference
    of the means, and the rule 'upper end of the interval >= 0'; live and committed layouts mix."""
    sys.path.insert(0, str(BENCH))
    try:
        import checkpoint_screen as cs
    finally:
        sys.path.remove(str(BENCH))
    a = [_fake_run(tmp_path / "a", 0, 100.0, 0.2, 0.5), _fake_run(tmp_path / "a", 1, 200.0, 0.4, 0.3, live=False)]
    b = [_fake_run(tmp_path / "b", 0, 150.0, 0.6, 0.1, precision="bf16", image_losses=(2.0, 2.0, 2.0)),
         _fake_run(tmp_path / "b", 1, 170.0, 0.2, 0.1, precision="bf16", image_losses=(3.0, 3.0, 3.0))]
    out = cs.summarise({"fp32": a, "bf16": b}, step=3000, window=1500, rule="bf16")
    r0 = out["arms"]["fp32"]["runs"][0]
    assert r0["wm"]["image_loss"] == pytest.approx((1.0 + 2.0 + 4.0) / 3)  # 2000, 2500, 3000; not 1000 or 3500
    assert r0["wm"]["total_loss"] == pytest.approx((2.0 + 3.0 + 5.0) / 3)
    assert r0["wall_minutes"] == pytest.approx(240.0 / 60) and r0["wm"]["kl"] is None
    assert r0["wm_update_s"] == pytest.approx(0.2)  # median of 0.1, 0.2, 0.3 (the records up to the step)
    assert r0["precision"] == "fp32" and out["arms"]["bf16"]["runs"][1]["precision"] == "bf16"
    assert out["arms"]["fp32"]["means"]["return_mean"][0] == pytest.approx(150.0)
    assert out["arms"]["bf16"]["means"]["return_mean"][0] == pytest.approx(160.0)
    d = out["differences"]["bf16"]
    assert d["return_mean"][0] == pytest.approx(10.0)
    # two seeds per arm: the bootstrap's extremes are the arms' extreme pairs (150 - 200, 170 - 100)
    assert -50.0 <= d["return_mean"][1] <= 10.0 <= d["return_mean"][2] <= 70.0
    assert d["success_rate"][0] == pytest.approx(0.1) and d["end_crash_vehicle"][0] == pytest.approx(-0.3)
    assert d["wm/image_loss"][0] == pytest.approx(2.5 - 7.0 / 3)
    assert out["rule"]["holds"] and out["rule"]["difference"] == d["return_mean"]
    # a clear loss fails the rule
    c = [_fake_run(tmp_path / "c", s, 10.0 + s, 0.0, 0.9, precision="bf16") for s in (0, 1)]
    lost = cs.summarise({"fp32": a, "bf16": c}, step=3000, rule="bf16")
    assert lost["rule"]["difference"][2] < 0 and not lost["rule"]["holds"]
    text = cs.markdown(out, "T", "cmd")
    assert "| fp32 | 0 | fp32 | 100.0 ± 1.0 | 20% | 50% |" in text and "— **holds**" in text
    with pytest.raises(SystemExit, match="no test evaluation of the checkpoint at env step 4,500"):
        cs.summarise({"fp32": a, "bf16": b}, step=4500)
    with pytest.raises(SystemExit, match="a seed appears twice"):
        cs.summarise({"fp32": [a[0], a[0]], "bf16": b}, step=3000)
    with pytest.raises(SystemExit, match="--rule 'fp32'"):
        cs.summarise({"fp32": a, "bf16": b}, step=3000, rule="fp32")
