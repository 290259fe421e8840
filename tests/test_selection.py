"""Model selection on the ``val`` scenarios (``train.val_every``, training/selection.py): the pure
bookkeeping against hand-made histories, and the trainer on the simulator-free task: which steps
it validates, that RUN/best/ holds exactly the policy the history calls best (its test evaluation
through ``dreamer-sac eval --best`` repeats the run's ``best_eval``), and kill + resume."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import safetensors.torch
import torch

from dreamer_sac.cli import main as cli_main
from dreamer_sac.envs.config import SCENARIO_SETS
from dreamer_sac.training import loop
from dreamer_sac.training.checkpoint import latest_checkpoint, load_checkpoint
from dreamer_sac.training.logger import read_metrics
from dreamer_sac.training.selection import Selection
from helpers import train_killed_after_checkpoint


def _m(ret: float, success: float = 0.0) -> dict:
    return {"return_mean": ret, "success_rate": success, "route_completion_mean": 0.5, "ignored": 1.0}


# ----------------------------------------------------------------------------- the bookkeeping
def test_best_is_the_highest_mean_return_and_a_tie_keeps_the_earlier():
    sel = Selection()
    assert sel.best is None and sel.best_step is None
    assert sel.add(100, _m(10.0)) is True
    assert sel.add(200, _m(30.0, 0.5)) is True
    assert sel.add(300, _m(30.0)) is False, "a tie keeps the earlier policy"
    assert sel.add(400, _m(-5.0)) is False
    assert sel.best_step == 200 and sel.best == {"step": 200, "return_mean": 30.0, "success_rate": 0.5,
                                                  "route_completion_mean": 0.5}
    assert [e["step"] for e in sel.history] == [100, 200, 300, 400]
    assert sel.validated(300) and not sel.validated(350)
    with pytest.raises(ValueError, match="nan"):
        sel.add(500, _m(float("nan")))


def test_round_trip_and_rewind_on_resume():
    sel = Selection()
    for step, ret in ((100, 10.0), (200, 50.0), (300, 20.0), (400, 70.0)):
        sel.add(step, _m(ret))
    doc = sel.to_dict("val", 20)
    assert doc["best_step"] == 400 and doc["best"]["return_mean"] == 70.0 and doc["episodes"] == 20
    again = Selection.from_dict(json.loads(json.dumps(doc)))
    assert again == sel
    # resumed at 300 with RUN/best holding step 400 (a later, lost stretch): no best until the next save
    r = sel.rewound(300, saved_best_step=400)
    assert [e["step"] for e in r.history] == [100, 200, 300] and r.best_step is None
    assert r.add(400, _m(60.0)) is True, "with no best, the next validation is saved"
    # resumed at 300 with RUN/best holding step 200, the best of the kept history: it stays
    sel2 = Selection()
    for step, ret in ((100, 10.0), (200, 50.0), (300, 20.0)):
        sel2.add(step, _m(ret))
    r2 = sel2.rewound(300, saved_best_step=200)
    assert r2.best_step == 200 and r2.add(400, _m(40.0)) is False
    # RUN/best holds a policy that is not the kept history's best (an inconsistent directory): no best
    assert sel2.rewound(300, saved_best_step=100).best_step is None
    assert sel2.rewound(300, saved_best_step=None).best_step is None


def test_val_scenarios_are_their_own_map_seeds():
    start, n = SCENARIO_SETS["val"]
    val = set(range(start, start + n))
    for name, (s, k) in SCENARIO_SETS.items():
        if name != "val":
            assert not (val & set(range(s, s + k))), f"val shares map seeds with {name}"


# ----------------------------------------------------------------------------- the trainer (fake task)
STEPS, VAL_EVERY, VAL_FROM, CHECKPOINT = 48, 12, 24, 24
SETS = ["env.kind=fake", "env.horizon=20", "train.async_env=false", "train.threads=1", "train.precision=fp32",
        "train.tensorboard=false", f"train.total_steps={STEPS}", "train.prefill=16", "train.log_every=8",
        f"train.checkpoint_every={CHECKPOINT}", "train.eval_every=0", "train.final_eval_episodes=2",
        "train.train_ratio=0.5", "seed=5", f"train.val_every={VAL_EVERY}", f"train.val_from={VAL_FROM}",
        "train.val_episodes=2"]


def _train(out: Path, extra=()) -> int:
    argv = ["train", "--algo", "dreamer-sac", "--preset", "debug", "--out", str(out), "--no-progress"]
    for s in SETS + list(extra):
        argv += ["--set", s]
    return cli_main(argv)


# validation returns scripted per step, so the best (step 36) is neither the first nor the final policy
SCRIPTED_VAL = {24: 5.0, 36: 9.0, 48: 1.0}


def _scripted_val(original, returns=SCRIPTED_VAL):
    def evaluate(self, episodes, scenarios="test", video_path=None):
        metrics = original(self, episodes, scenarios, video_path)
        if scenarios == "val":
            metrics["return_mean"] = returns[self.counters["step"]]
        return metrics
    return evaluate


@pytest.fixture(scope="module")
def selected_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("sel") / "run"
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(loop.Trainer, "evaluate", _scripted_val(loop.Trainer.evaluate))
        assert _train(out, ["train.checkpoint_every=12", "train.keep_checkpoints=10"]) == 0
    return out


def test_trainer_validates_from_val_from_every_val_every_and_at_the_end(selected_run):
    sel = json.loads((selected_run / "selection.json").read_text())
    steps = [e["step"] for e in sel["history"]]
    assert steps == [24, 36, 48], "validations at val_from, every val_every after it, and the final policy once"
    assert sel["scenarios"] == "val" and sel["episodes"] == 2
    assert [e["return_mean"] for e in sel["history"]] == [5.0, 9.0, 1.0]
    assert sel["best_step"] == 36 and sel["best"] == sel["history"][1]
    logged = [r for r in read_metrics(selected_run / "metrics.jsonl") if "val/return_mean" in r]
    assert [r["step"] for r in logged] == steps
    assert [r["val/return_mean"] for r in logged] == [e["return_mean"] for e in sel["history"]]
    assert all(r["val/episodes"] == 2 for r in logged)


def test_best_checkpoint_holds_the_best_policy_and_eval_best_repeats_best_eval(selected_run):
    sel = json.loads((selected_run / "selection.json").read_text())
    ckpt = latest_checkpoint(selected_run / "best")
    assert ckpt.name == "ckpt_000000036" and load_checkpoint(ckpt, None, None, strict=False)["step"] == 36
    assert json.loads((ckpt / "state.json").read_text())["optimizers"] == {}, "weights only: no optimiser state"
    walls = [load_checkpoint(c, None, None, strict=False)["state"]["counters"]["wall_time"]
             for c in (selected_run / "checkpoints" / "ckpt_000000024", ckpt, selected_run / "checkpoints" / "ckpt_000000048")]
    assert walls[0] < walls[1] < walls[2], "the best's wall time is its own, not the previous checkpoint's"
    same_step = safetensors.torch.load_file(str(selected_run / "checkpoints" / "ckpt_000000036" / "model.safetensors"))
    best_weights = safetensors.torch.load_file(str(ckpt / "model.safetensors"))
    assert best_weights.keys() == same_step.keys()
    assert all(torch.equal(best_weights[k], same_step[k]) for k in same_step), "RUN/best = the policy of step 36"
    summary = json.loads((selected_run / "train_summary.json").read_text())
    assert summary["best_step"] == 36 and summary["best_val"] == sel["best"]
    assert summary["best_eval"]["episodes"] == 2 and summary["final_eval"]["episodes"] == 2
    logged = [r for r in read_metrics(selected_run / "metrics.jsonl") if "eval/best_step" in r]
    assert len(logged) == 1 and logged[0]["eval/best/return_mean"] == summary["best_eval"]["return_mean"]
    assert cli_main(["eval", str(selected_run), "--best", "--episodes", "2"]) == 0
    result = json.loads((selected_run / "eval_test_best.json").read_text())
    assert result["step"] == sel["best_step"]
    assert result["summary"]["return_mean"] == pytest.approx(summary["best_eval"]["return_mean"], abs=1e-9), \
        "RUN/best must hold the very policy whose test evaluation the run reported"
    assert not (selected_run / "eval_test.json").exists(), "--best must not overwrite the final policy's file"


def test_eval_best_without_selection_is_one_clear_error(tmp_path, capsys, selected_run):
    assert cli_main(["eval", str(selected_run / "checkpoints"), "--best"]) == 2
    assert "give the run directory" in capsys.readouterr().err
    plain = tmp_path / "plain"
    assert _train(plain, ["train.val_every=0"]) == 0
    assert "best_eval" not in json.loads((plain / "train_summary.json").read_text())
    assert cli_main(["eval", str(plain), "--best"]) == 2
    assert "train.val_every > 0" in capsys.readouterr().err


def test_eval_selected_is_the_reported_policy_under_the_plain_file_name(tmp_path, capsys, selected_run):
    """`dreamer-sac experiment` evaluates with --selected: RUN/best where the run selected, else the
    newest checkpoint; the plain eval_<set>.json names it and checkpoint_kind says which."""
    out = tmp_path / "sel_out"
    assert cli_main(["eval", str(selected_run), "--selected", "--episodes", "2", "--out", str(out)]) == 0
    result = json.loads((out / "eval_test.json").read_text())
    summary = json.loads((selected_run / "train_summary.json").read_text())
    assert result["checkpoint_kind"] == "best" and result["step"] == 36
    assert result["summary"]["return_mean"] == pytest.approx(summary["best_eval"]["return_mean"], abs=1e-9)
    plain = tmp_path / "plain"
    assert _train(plain, ["train.val_every=0"]) == 0
    assert cli_main(["eval", str(plain), "--selected", "--episodes", "2"]) == 0
    result = json.loads((plain / "eval_test.json").read_text())
    assert result["checkpoint_kind"] == "latest" and result["step"] == STEPS
    assert cli_main(["eval", str(plain), "--selected", "--best"]) == 2
    assert "give one" in capsys.readouterr().err


def test_bad_selection_config_is_a_config_error(tmp_path, capsys):
    assert _train(tmp_path / "r", ["train.val_every=-1"]) == 2
    assert "train.val_every" in capsys.readouterr().err
    assert _train(tmp_path / "r", ["train.val_episodes=0"]) == 2
    assert "train.val_episodes" in capsys.readouterr().err


def test_killed_run_resumes_its_selection_without_repeating_a_validation(tmp_path, monkeypatch):
    out = tmp_path / "run"
    train_killed_after_checkpoint(monkeypatch, lambda: _train(out), CHECKPOINT)
    assert [e["step"] for e in json.loads((out / "selection.json").read_text())["history"]] == [24]
    assert cli_main(["train", "--resume", str(out), "--no-progress"]) == 0
    resumed = json.loads((out / "selection.json").read_text())
    assert [e["step"] for e in resumed["history"]] == [24, 36, 48]
    # (the resumed run drops the episode the kill cut off, so its numbers need not repeat an uninterrupted run's)
    best = max(resumed["history"], key=lambda e: (e["return_mean"], -e["step"]))
    assert resumed["best_step"] == best["step"]
    assert load_checkpoint(latest_checkpoint(out / "best"), None, None, strict=False)["step"] == best["step"]


def test_eval_best_reuses_the_final_evaluation_when_the_final_policy_is_the_best(tmp_path, monkeypatch):
    """A grid evaluates the final and the selected policy; when the last validation won, both are
    one set of weights, so `eval --best` takes the newest checkpoint's evaluation of the same task
    (named in same_as) instead of driving it again; on another task or episode count it drives."""
    out = tmp_path / "run"
    with pytest.MonkeyPatch.context() as mp:  # the final policy validates best
        mp.setattr(loop.Trainer, "evaluate", _scripted_val(loop.Trainer.evaluate, {24: 1.0, 36: 2.0, 48: 3.0}))
        assert _train(out) == 0
    assert json.loads((out / "selection.json").read_text())["best_step"] == STEPS
    assert cli_main(["eval", str(out), "--episodes", "2"]) == 0
    final = json.loads((out / "eval_test.json").read_text())
    import dreamer_sac.commands.evaluate as ev

    def no_driving(*a, **k):
        raise AssertionError("the best policy was driven again")

    monkeypatch.setattr(ev, "evaluate", no_driving)
    assert cli_main(["eval", str(out), "--best", "--episodes", "2"]) == 0
    best = json.loads((out / "eval_test_best.json").read_text())
    assert best["same_as"] == "eval_test.json" and best["checkpoint_kind"] == "best"
    assert best["summary"] == final["summary"] and best["episodes"] == final["episodes"] and best["step"] == STEPS
    monkeypatch.undo()
    assert cli_main(["eval", str(out), "--best", "--episodes", "1"]) == 0  # another count: driven
    assert "same_as" not in json.loads((out / "eval_test_best.json").read_text())
