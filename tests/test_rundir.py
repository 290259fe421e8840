"""RunDir names every file of a run directory (the layout documented in docs/architecture.md)."""

from __future__ import annotations

from dreamer_sac.utils.rundir import RunDir


def test_run_dir_names_the_layout(tmp_path):
    run = RunDir(tmp_path)
    assert (run.config.name, run.run_info.name, run.metrics.name, run.summary.name) == (
        "config.json", "run_info.json", "metrics.jsonl", "train_summary.json")
    assert (run.checkpoints.name, run.replay.name, run.tensorboard.name) == ("checkpoints", "replay", "tb")
    assert run.eval_json("long").name == "eval_long.json" and run.eval_markdown("long").name == "eval_long.md"
    assert run.eval_video("test").name == "eval_test.gif" and run.imagine_video("test").name == "imagine_test.gif"
    assert RunDir.eval_label(run.eval_json("test-seeds5000-5009")) == "test-seeds5000-5009"
    assert RunDir.eval_label(run.imagine_video("long")) == "long"
    assert RunDir(run).path == tmp_path


def test_run_dir_lists_evaluations_and_knows_a_started_run(tmp_path):
    run = RunDir(tmp_path / "run")
    run.path.mkdir()
    assert not run.holds_run()
    for name in ("eval_test.json", "eval_long.json", "eval_test.gif", "imagine_test.gif", "other.json"):
        (run.path / name).write_text("{}")
    assert [p.name for p in run.eval_jsons()] == ["eval_long.json", "eval_test.json"]
    assert [p.name for p in run.eval_videos()] == ["eval_test.gif"]
    assert [p.name for p in run.imagine_videos()] == ["imagine_test.gif"]
    run.checkpoints.mkdir()
    assert run.holds_run()
    run.clear()
    assert not run.path.exists()


def test_machine_description_names_the_cpu_model_and_amx():
    """Runs on different CPU models are not comparable at equal wall time: the record must say which."""
    from dreamer_sac.utils.machine import cpu_model, machine_description

    xeon = "processor\t: 0\nmodel name\t: Intel(R) Xeon(R) Platinum 8480+\nflags\t\t: fpu avx512f amx_bf16 amx_tile\n" * 2
    amd = "processor\t: 0\nmodel name\t: AMD EPYC\nflags\t\t: fpu avx2 vaes\n"
    assert cpu_model(xeon) == "Intel(R) Xeon(R) Platinum 8480+, AVX-512, AMX"
    assert cpu_model(amd) == "AMD EPYC, AVX2, no AMX"
    # two hosts that both call themselves "AMD EPYC" (issue 12: other speed, other rounding)
    zen4 = ("processor\t: 0\ncpu family\t: 25\nmodel\t\t: 17\nmodel name\t: AMD EPYC\n"
            "flags\t\t: fpu avx2 avx512f avx512_bf16\n")
    assert cpu_model(zen4) == "AMD EPYC (family 25, model 17), AVX-512 with bf16, no AMX"
    assert cpu_model("model name\t: X\n") == "X, no AVX2, no AMX"  # no flags line
    assert cpu_model("") != ""  # no model line: the platform's name
    assert "CPU cores" in machine_description()
