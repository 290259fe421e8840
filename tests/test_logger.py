"""Metrics logger (JSONL + TensorBoard, resume without duplicates) and the non-finite guards."""

import json
import math

import numpy as np
import pytest
import torch

from dreamer_sac.utils.guards import NonFiniteError, check_finite
from dreamer_sac.training.logger import Logger, read_metrics


def steps_of(records, prefix="train"):
    return [r["step"] for r in records if any(k.startswith(prefix + "/") for k in r)]


def test_lines_are_strict_json_with_prefixed_keys_and_null_for_nonfinite(tmp_path):
    with Logger(tmp_path, use_tensorboard=False) as log:
        log.log(1, {"loss": 1.5, "n": 3, "t": torch.tensor(2.0), "np": np.float32(0.25)}, prefix="train")
        log.log(1, {"return": float("nan"), "len": float("inf"), "x": torch.tensor(float("-inf"))}, prefix="eval")
        log.log(2, {"score": 0.5}, prefix="report")
    lines = (tmp_path / "metrics.jsonl").read_text().splitlines()
    recs = [json.loads(line, parse_constant=lambda c: pytest.fail(f"non-standard {c}")) for line in lines]
    assert recs[0]["step"] == 1 and isinstance(recs[0]["time"], float)
    assert {k: recs[0][k] for k in ("train/loss", "train/n", "train/t", "train/np")} == {
        "train/loss": 1.5, "train/n": 3, "train/t": 2.0, "train/np": 0.25}
    assert recs[1]["eval/return"] is None and recs[1]["eval/len"] is None and recs[1]["eval/x"] is None
    assert recs[2] == {"step": 2, "time": recs[2]["time"], "report/score": 0.5}
    assert read_metrics(tmp_path) == recs


def test_tensorboard_scalars_are_written(tmp_path):
    log = Logger(tmp_path)
    log.log(5, {"loss": 1.0}, prefix="train")
    log.close()
    events = list((tmp_path / "tb").glob("events.out.tfevents.*"))
    assert events and events[0].stat().st_size > 0
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(tmp_path / "tb"))
    acc.Reload()
    assert [(e.step, e.value) for e in acc.Scalars("train/loss")] == [(5, 1.0)]


def test_half_written_last_line_is_skipped_and_dropped_on_reopen(tmp_path):
    with Logger(tmp_path, use_tensorboard=False) as log:
        for s in range(3):
            log.log(s, {"loss": float(s)})
    with open(tmp_path / "metrics.jsonl", "a") as f:
        f.write('{"step": 3, "time": 1.0, "train/lo')  # killed mid-write
    assert steps_of(read_metrics(tmp_path)) == [0, 1, 2]
    with Logger(tmp_path, use_tensorboard=False) as log:  # plain reopen (no resume) repairs the tail
        log.log(3, {"loss": 3.0})
    assert steps_of(read_metrics(tmp_path)) == [0, 1, 2, 3]
    (tmp_path / "metrics.jsonl").write_text('{"step": 0}\nGARBAGE\n{"step": 1}\n')
    with pytest.raises(ValueError, match="line 2"):
        read_metrics(tmp_path)
    with pytest.warns(UserWarning):
        assert [r["step"] for r in read_metrics(tmp_path, strict=False)] == [0, 1]


def test_resume_drops_lines_after_the_checkpoint_step_no_gap_no_duplicate(tmp_path):
    log = Logger(tmp_path, use_tensorboard=False)
    for s in range(0, 100, 10):  # crashed after step 90, last checkpoint at step 50
        log.log(s, {"loss": s / 10})
        if s % 20 == 0:
            log.log(s, {"return": s}, prefix="eval")
    log.close()
    with open(tmp_path / "metrics.jsonl", "a") as f:
        f.write('{"step": 100, "ti')
    log = Logger(tmp_path, use_tensorboard=False, resume_step=50)
    assert steps_of(read_metrics(tmp_path)) == [0, 10, 20, 30, 40, 50]
    for s in range(60, 120, 10):
        log.log(s, {"loss": s / 10})
    log.close()
    train = steps_of(read_metrics(tmp_path))
    assert train == list(range(0, 120, 10))
    assert steps_of(read_metrics(tmp_path), "eval") == [0, 20, 40]


def test_resume_with_tensorboard_purges_later_events(tmp_path):
    log = Logger(tmp_path)
    for s in range(5):
        log.log(s, {"v": float(s)})
    log.close()
    log = Logger(tmp_path, resume_step=2)
    for s in range(3, 5):
        log.log(s, {"v": 10.0 + s})
    log.close()
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(tmp_path / "tb"))
    acc.Reload()
    assert [(e.step, e.value) for e in acc.Scalars("train/v")] == [(0, 0.0), (1, 1.0), (2, 2.0), (3, 13.0), (4, 14.0)]


def test_log_rejects_bad_values(tmp_path):
    with Logger(tmp_path, use_tensorboard=False) as log:
        with pytest.raises(TypeError):
            log.log(0, {"s": "text"})
        with pytest.raises(ValueError):
            log.log(0, {"v": torch.ones(3)})


# ----------------------------------------------------------------------------- guards
def test_check_finite_names_first_bad_entry():
    check_finite({"a": torch.tensor(1.0), "b": torch.ones(3), "c": 2.0})
    with pytest.raises(NonFiniteError) as ei:
        check_finite({"ok": torch.tensor(1.0), "model": torch.tensor([1.0, math.nan]), "critic": torch.tensor(math.inf)})
    assert ei.value.name == "model" and "model" in str(ei.value) and math.isnan(ei.value.value)
    with pytest.raises(NonFiniteError, match="'actor'"):
        check_finite({"actor": float("inf")}, what="loss")
    assert issubclass(NonFiniteError, RuntimeError)


def test_check_finite_costs_one_sync_on_success(monkeypatch):
    calls = []
    real = torch.Tensor.item

    def counting(self):
        calls.append(1)
        return real(self)

    monkeypatch.setattr(torch.Tensor, "item", counting)
    check_finite({f"l{i}": torch.tensor(float(i)) for i in range(10)})
    assert len(calls) == 1

