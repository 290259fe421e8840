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


@pytest.mark.long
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


@pytest.mark.long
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
    assert base["info"]["params"]["actor_critic"] == ours["info"]["params"]["actor_critic"]
    assert d["ratios"]["ours_over_baseline_median"] == pytest.approx(ours["full"]["median"] / base["full"]["median"])


@pytest.mark.long
def test_iteration_benchmark_times_dreamerv3_against_dreamer_sac_on_one_world_model(tmp_path):
    """--ab-algo dreamerv3: the baseline side is the DreamerV3 baseline (same world model, its own
    actor-critic and horizon), alternating with Dreamer-SAC; its rows are imagined only."""
    d = run_iteration(tmp_path, "--ab-algo", "dreamerv3", "--set", "dreamerv3.horizon=3")
    ours, base = d["sides"]["ours"], d["sides"]["baseline"]
    assert ours["info"]["algo"] == "dreamer-sac" and base["info"]["algo"] == "dreamerv3"
    assert ours["info"]["horizon"] == 2 and base["info"]["horizon"] == 3
    assert base["info"]["params"]["world_model"] == ours["info"]["params"]["world_model"]
    assert base["info"]["params"]["actor_critic"] != ours["info"]["params"]["actor_critic"]
    assert base["rows"] == {"real": 0.0, "imagined": 3.0 * 2 * 4}  # H x B x T starts
    assert ours["rows"]["real"] > 0
    for phase in ("world_model", "imagination", "critic", "actor"):
        assert base[phase]["median"] > 0


def _run_with_replay(path, algo, sets=()):
    """A run directory (untrained checkpoint) with a saved replay of random rows, as --run reads it."""
    sys.path.insert(0, str(BENCH))
    sys.path.insert(0, str(ROOT / "tests"))
    import iteration
    from fake_runs import make_untrained_run

    from dreamer_sac.presets import resolve
    from dreamer_sac.replay import SequenceReplay

    run = make_untrained_run(path, algo=algo, sets=["env.image_size=16", *sets])
    env = resolve(algo, "debug", ["env.image_size=16", *sets]).env
    replay = SequenceReplay(600, env.image_shape, env.vector_dim, env.action_dim, seed=0)
    iteration.fill_replay(replay, 600, 0)
    replay.save(run / "replay")
    return run


@pytest.mark.long
def test_iteration_benchmark_times_trained_runs_with_their_own_config_and_replay(tmp_path):
    """--run / --ab-run: each side is a run directory (checkpoint + saved replay), alternating; the
    sides' info names the run and its config, e.g. an adaptive horizon against a fixed one."""
    fixed = _run_with_replay(tmp_path / "fixed", "dreamer-sac", ["dreamer_sac.horizon=2"])
    adaptive = _run_with_replay(tmp_path / "adaptive", "dreamer-sac",
                                ["dreamer_sac.horizon_mode=adaptive", "dreamer_sac.max_horizon=3"])
    d = run_iteration(tmp_path, "--run", str(adaptive), "--ab-run", str(fixed))
    ours, base = d["sides"]["ours"], d["sides"]["baseline"]
    assert ours["info"]["run"] == str(adaptive) and base["info"]["run"] == str(fixed)
    assert ours["info"]["horizon_mode"] == "adaptive" and ours["info"]["max_horizon"] == 3
    assert base["info"]["horizon_mode"] == "fixed" and base["info"]["horizon"] == 2
    assert ours["info"]["trained_step"] == base["info"]["trained_step"] == 7 and ours["info"]["replay_rows"] == 600
    assert ours["info"]["image_shape"][1:] == [16, 16]  # the run's config, not the flags' defaults
    assert base["rows"]["imagined"] <= 2 * ours["info"]["batch"] * ours["info"]["seq"]
    assert ours["full"]["median"] > 0 and base["full"]["median"] > 0


def test_iteration_benchmark_refuses_a_run_without_checkpoint_or_replay(tmp_path, capsys):
    sys.path.insert(0, str(BENCH))
    sys.path.insert(0, str(ROOT / "tests"))
    import iteration
    from fake_runs import make_untrained_run

    bare = make_untrained_run(tmp_path / "bare")  # config and checkpoint, no replay/
    with pytest.raises(SystemExit):
        iteration.main(["--run", str(bare)])
    assert f"--run {bare}: not a run directory with config.json, a checkpoint and a saved replay/" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        iteration.main(["--run", str(bare), "--set", "train.batch_size=4"])
    assert "a trained run brings its own config; not with --set" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        iteration.main(["--ab-run", str(bare)])
    assert "--ab-run: give --run too" in capsys.readouterr().err


def test_iteration_benchmark_rejects_dreamerv3_where_it_has_no_meaning(capsys):
    sys.path.insert(0, str(BENCH))
    import iteration

    with pytest.raises(SystemExit):
        iteration.main(["--preset", "debug", "--scaling", "--algo", "dreamerv3"])
    assert "--scaling varies dreamer_sac.horizon: only with --algo dreamer-sac" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        iteration.main(["--preset", "debug", "--sheeprl", "--ab-algo", "dreamerv3"])
    assert "--sheeprl: SheepRL's side is timed against Dreamer-SAC's iteration" in capsys.readouterr().err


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


@pytest.mark.long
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
    """benchmarks/summarize.py renders the committed speed results into results/README.md's tables."""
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


DEVICE_CHECK = BENCH / "device_check.sh"


def test_device_check_names_a_bad_mode_and_a_missing_out():
    r = subprocess.run(["bash", str(DEVICE_CHECK), "bogus"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "unknown mode 'bogus'" in r.stderr
    env = {k: v for k, v in os.environ.items() if k != "OUT"}
    r = subprocess.run(["bash", str(DEVICE_CHECK), "run"], env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode != 0 and "set OUT" in r.stderr


@pytest.mark.long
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
    # one seed in an arm: the difference of the means, no interval, and the rule undecided
    one = cs.summarise({"fp32": a, "bf16": b[:1]}, step=3000, rule="bf16")
    assert one["rule"]["difference"] == [pytest.approx(0.0), None, None] and one["rule"]["holds"] is None
    one_text = cs.markdown(one, "T", "cmd")
    assert "+0.0 (1 seed an arm: no interval) — **undecided (1 seed an arm)**" in one_text
    with pytest.raises(SystemExit, match="no test evaluation of the checkpoint at env step 4,500"):
        cs.summarise({"fp32": a, "bf16": b}, step=4500)
    with pytest.raises(SystemExit, match="a seed appears twice"):
        cs.summarise({"fp32": [a[0], a[0]], "bf16": b}, step=3000)
    with pytest.raises(SystemExit, match="--rule 'fp32'"):
        cs.summarise({"fp32": a, "bf16": b}, step=3000, rule="fp32")


# ------------------------------------------------------------------ every maintained script still runs
def test_every_benchmark_script_is_listed_in_the_readme_and_has_a_test():
    """benchmarks/README.md lists every script in benchmarks/, and every script is named by a test
    (here or in the test files that cover one script each)."""
    readme = (BENCH / "README.md").read_text()
    scripts = sorted(p.name for p in BENCH.iterdir() if p.suffix in (".py", ".sh"))
    assert [s for s in scripts if f"`{s}`" not in readme] == []
    tests = "".join(p.read_text() for p in (ROOT / "tests").glob("test_*.py"))
    assert [s for s in scripts if s not in tests] == []


@pytest.mark.parametrize("script", ["run_all.sh", "ablate_hot_path.sh"])
def test_the_shell_runners_parse_and_call_only_what_exists(script):
    """run_all.sh / ablate_hot_path.sh: valid bash; every benchmarks/*.py they call exists, and every
    --ab variant they pass is one iteration.py knows."""
    import re

    text = (BENCH / script).read_text()
    subprocess.run(["bash", "-n", str(BENCH / script)], check=True)
    called = set(re.findall(r"benchmarks/(\w+\.py)", text))
    assert called and all((BENCH / c).is_file() for c in called), called
    sys.path.insert(0, str(BENCH))
    try:
        import iteration
    finally:
        sys.path.remove(str(BENCH))
    assert set(re.findall(r"--ab (\w+)", text)) <= set(iteration.VARIANTS)


def test_layer_norm_bf16_accuracy_runs_and_writes_its_json(tmp_path):
    out = tmp_path / "ln.json"
    subprocess.run([sys.executable, str(BENCH / "layer_norm_bf16.py"), "--skip-time", "--threads", "1", "--out", str(out)],
                   cwd=ROOT, check=True, capture_output=True, text=True, timeout=300)
    d = json.loads(out.read_text())
    assert d and "accuracy" in json.dumps(d)


def test_fake_task_trains_and_evaluates_four_ways_at_tiny_size(monkeypatch):
    """benchmarks/fake_task.py's one run (train on the fake task, evaluate the four latent/action
    modes), with the learning test's config cut to 40 updates."""
    sys.path.insert(0, str(BENCH))
    try:
        import fake_task
        import test_learning
    finally:
        sys.path.remove(str(BENCH))
    sets = [s for s in test_learning.SETS if not s.startswith(("train.total_steps", "train.final_eval_episodes"))]
    monkeypatch.setattr(test_learning, "SETS", sets + ["train.total_steps=240"])
    evaluate_modes = fake_task.evaluate_modes
    monkeypatch.setattr(fake_task, "evaluate_modes", lambda run: evaluate_modes(run, episodes=2))
    r = fake_task.one(0, "fp32")
    assert r["updates"] == 40 and set(r["eval_modes"]) == set(fake_task.MODES)


def test_sheeprl_update_parses_its_arguments_without_sheeprl():
    """benchmarks/sheeprl_update.py runs inside .bench_env (SheepRL); here only its command line."""
    r = subprocess.run([sys.executable, str(BENCH / "sheeprl_update.py"), "--help"], cwd=ROOT, capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0 and "--serve" in r.stdout and "--precision" in r.stdout


@pytest.mark.simulator
def test_acting_times_a_few_metadrive_steps(tmp_path):
    """benchmarks/acting.py with MetaDrive at a tiny size: the agent's time against the env step."""
    out = tmp_path / "acting.json"
    subprocess.run([sys.executable, str(BENCH / "acting.py"), "--sizes", "48", "--steps", "3", "--warmup", "1",
                    "--out", str(out)], cwd=ROOT, check=True, capture_output=True, text=True, timeout=600)
    d = json.loads(out.read_text())
    assert [r["image_size"] for r in d["results"]] == [48] and "cpu" in d["results"][0]["agents"]


def test_eval_workers_times_one_and_two_workers_on_the_same_episodes(tmp_path):
    """benchmarks/eval_workers.py on the simulator-free task: both sides drive the same episodes."""
    sys.path.insert(0, str(BENCH))
    try:
        import eval_workers
    finally:
        sys.path.remove(str(BENCH))

    out = tmp_path / "ew.json"
    res = eval_workers.main(["--preset", "debug", "--set", "env.kind=fake", "--set", "env.horizon=20", "--episodes", "3",
                             "--rounds", "1", "--out", str(out)])
    assert res["identical_episodes"] and set(res["median_s"]) == {"1", "2"} and res["env_steps"] > 0
    assert json.loads(out.read_text())["speedup"] == res["speedup"]
