"""train.schedule: config changes at fixed env steps, on the simulator-free task."""

from __future__ import annotations

import pytest

from dreamer_sac.agents import make_agent
from dreamer_sac.config import ConfigError
from dreamer_sac.presets import config_from_dict, resolve
from dreamer_sac.training.logger import read_metrics
from dreamer_sac.training.loop import build_trainer
from dreamer_sac.training.schedule import ConfigSchedule, ScheduleEntry, parse_schedule

BASE = ["env.kind=fake", "env.horizon=12", "train.async_env=false", "train.threads=1", "train.precision=fp32",
        "train.tensorboard=false", "train.total_steps=40", "train.prefill=10", "train.log_every=10",
        "train.final_eval_episodes=0", "train.checkpoint_every=0"]


def test_parse_schedule_sorts_by_step_and_keeps_the_order_of_equal_steps():
    got = parse_schedule(["300:sac.tau=0.05", "20:dreamer_sac.real_nstep=10", "300:dreamer_sac.horizon=3",
                          " 1_000 : sac.tau = 0.1 "])
    assert got == [ScheduleEntry(20, "dreamer_sac.real_nstep", "10"), ScheduleEntry(300, "sac.tau", "0.05"),
                   ScheduleEntry(300, "dreamer_sac.horizon", "3"), ScheduleEntry(1000, "sac.tau", "0.1")]
    assert str(got[1]) == "300:sac.tau=0.05"


@pytest.mark.parametrize("entry, match", [
    ("sac.tau=0.05", "expected STEP:KEY=VALUE"),
    ("100:sac.tau", "expected STEP:KEY=VALUE"),
    ("x:sac.tau=0.05", "'x' is not an integer"),
    ("-5:sac.tau=0.05", "STEP must be >= 0"),
    ("100:=0.05", "expected STEP:KEY=VALUE"),
])
def test_malformed_entries_name_the_entry(entry, match):
    with pytest.raises(ConfigError, match=match):
        resolve("dreamer-sac", "debug", {"train.schedule": [entry]})


def test_keys_outside_the_algorithms_live_keys_and_bad_values_are_config_errors():
    with pytest.raises(ConfigError, match=r"world_model.deter cannot change during a run of algo=dreamer-sac.*"
                                          r"dreamer_sac.real_nstep, dreamer_sac.horizon, sac.tau"):
        resolve("dreamer-sac", "debug", {"train.schedule": ["100:world_model.deter=64"]})
    with pytest.raises(ConfigError, match="cannot change during a run of algo=sac.*keys that can: none"):
        resolve("sac", "debug", {"train.schedule": ["100:sac.tau=0.05"]})
    with pytest.raises(ConfigError, match=r"train.schedule entry '100:sac.tau=fast'.*expected a number"):
        resolve("dreamer-sac", "debug", {"train.schedule": ["100:sac.tau=fast"]})
    # the block's own validation of the new value (real_nstep needs real rows)
    with pytest.raises(ConfigError, match=r"train.schedule entry '100:dreamer_sac.real_nstep=10'.*use_real"):
        resolve("dreamer-sac", "debug", ["dreamer_sac.use_real=false"] + ["train.schedule=[\"100:dreamer_sac.real_nstep=10\"]"])


def test_schedule_from_the_command_line_forms_and_saved_configs():
    json_form = resolve("dreamer-sac", "debug", ['train.schedule=["30:sac.tau=0.05","20:dreamer_sac.real_nstep=4"]'])
    bare_form = resolve("dreamer-sac", "debug", ["train.schedule=30:sac.tau=0.05,20:dreamer_sac.real_nstep=4"])
    assert json_form.train.schedule == bare_form.train.schedule == ["30:sac.tau=0.05", "20:dreamer_sac.real_nstep=4"]
    assert config_from_dict(json_form.to_dict()).train.schedule == json_form.train.schedule
    assert resolve("dreamer-sac", "cpu").train.schedule == []  # no preset schedules anything


def test_config_schedule_applies_entries_when_their_step_is_reached():
    cfg = resolve("dreamer-sac", "debug", {"train.schedule": ["5:sac.tau=0.05", "5:dreamer_sac.real_nstep=3",
                                                              "8:sac.tau=0.5"]})
    seen = []
    sched = ConfigSchedule(cfg, on_change=lambda e, v: seen.append((e.key, v)))
    assert sched.advance(4) == [] and cfg.sac.tau == 0.005 and cfg.dreamer_sac.real_nstep == 1
    assert [str(e) for e in sched.advance(5)] == ["5:sac.tau=0.05", "5:dreamer_sac.real_nstep=3"]
    assert cfg.sac.tau == 0.05 and cfg.dreamer_sac.real_nstep == 3  # coerced to the fields' types
    assert sched.advance(6) == []
    assert [str(e) for e in sched.advance(20)] == ["8:sac.tau=0.5"] and cfg.sac.tau == 0.5
    assert seen == [("sac.tau", 0.05), ("dreamer_sac.real_nstep", 3), ("sac.tau", 0.5)]
    assert sched.applied == [(5, "5:sac.tau=0.05"), (5, "5:dreamer_sac.real_nstep=3"), (20, "8:sac.tau=0.5")]
    assert sched.pending == []


def test_a_run_switches_the_agents_targets_at_the_scheduled_step(tmp_path, capsys, monkeypatch):
    """The agent reads the changed values: the updates before env step 25 use 1-step targets and
    tau 0.005, those from step 25 on the 3-step targets and tau 0.05 (recorded per update)."""
    from dreamer_sac.agents import dreamer_sac as dsac
    from dreamer_sac.agents.sac import SAC

    cfg = resolve("dreamer-sac", "debug", BASE + ['train.schedule=["25:dreamer_sac.real_nstep=3","25:sac.tau=0.05"]'])
    agent = make_agent(cfg, "cpu")
    trainer = build_trainer(cfg, agent, tmp_path, progress=False)
    used = []  # (env step, real_nstep, tau) per target-network update
    nstep_calls = []
    real_rows = dsac.real_nstep_rows

    def spy_rows(feat, batch, sac, gamma, n):
        nstep_calls.append((trainer.counters["step"], n))
        return real_rows(feat, batch, sac, gamma, n)

    polyak = SAC.polyak_update

    def spy_polyak(self, *a, **kw):
        used.append((trainer.counters["step"], agent.cfg.real_nstep, self.cfg.tau))
        return polyak(self, *a, **kw)

    monkeypatch.setattr(dsac, "real_nstep_rows", spy_rows)
    monkeypatch.setattr(SAC, "polyak_update", spy_polyak)
    try:
        result = trainer.run()
    finally:
        trainer.close()
    assert used, "no SAC update ran"
    before = [u for u in used if u[0] < 25]
    after = [u for u in used if u[0] >= 25]
    assert before and after
    assert all(u[1:] == (1, 0.005) for u in before) and all(u[1:] == (3, 0.05) for u in after)
    assert nstep_calls and all(step >= 25 and n == 3 for step, n in nstep_calls)
    assert "train.schedule: from env step 25: dreamer_sac.real_nstep=3" in capsys.readouterr().out
    logged = [r for r in read_metrics(tmp_path) if "train/schedule/sac.tau" in r]
    assert [(r["step"], r["train/schedule/sac.tau"]) for r in logged] == [(25, 0.05)]
    assert result["schedule"] == {"applied": [{"step": 25, "entry": "25:dreamer_sac.real_nstep=3"},
                                              {"step": 25, "entry": "25:sac.tau=0.05"}], "pending": []}
