"""Tests of the lab's investigation scripts (not collected by `make test`: pyproject's testpaths is
["tests"]). Run them explicitly: ``.venv/bin/python -m pytest lab/tests``. The lab scripts are
records, not maintained tools; these tests were kept working when the scripts moved here."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "tests"))  # fake_runs, helpers
CRASHES = ROOT / "lab" / "why-it-crashes"
STANDS = ROOT / "lab" / "why-the-car-stands"
SELECTION = ROOT / "lab" / "model-selection"
LEARNING = ROOT / "lab" / "cpu-preset-learning"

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
    out = subprocess.run([sys.executable, str(CRASHES / "crash_data.py"), "replay", str(tmp_path)], cwd=ROOT,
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

    sys.path.insert(0, str(CRASHES))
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
    sys.path.insert(0, str(STANDS))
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

    sys.path.insert(0, str(STANDS))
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


def test_paired_screen_pairs_finals_by_seed_and_reproduces_the_committed_656f55c_summary():
    """The 656f55c screen's committed numbers come out of paired_screen.py from the committed run files,
    and the paired difference is the hand-computed mean of the per-seed differences."""
    sys.path.insert(0, str(STANDS))
    try:
        import paired_screen
    finally:
        sys.path.remove(str(STANDS))
    learning = STANDS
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
    sys.path.insert(0, str(SELECTION))
    try:
        import posthoc_selection as ps
    finally:
        sys.path.remove(str(SELECTION))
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


