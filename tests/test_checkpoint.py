"""Checkpoints (safetensors + JSON, atomic, never unpickling) and the atomic-write helpers."""

import builtins
import hashlib
import json
import os
import pickle
import random

import numpy as np
import pytest
import torch

import dreamer_sac.training.checkpoint as ckpt_mod
from dreamer_sac.training.checkpoint import (
    CheckpointError,
    latest_checkpoint,
    list_checkpoints,
    load_checkpoint,
    restore_rng,
    save_checkpoint,
)
from dreamer_sac.utils.atomic import atomic_dir, atomic_path, atomic_write_json, atomic_write_text


# ----------------------------------------------------------------------------- fixtures
class Net(torch.nn.Module):
    def __init__(self, hidden=5):
        super().__init__()
        self.body = torch.nn.Sequential(torch.nn.Linear(4, hidden), torch.nn.ReLU(), torch.nn.Linear(hidden, 2))
        self.norm = torch.nn.LayerNorm(2)
        self.register_buffer("count", torch.zeros((), dtype=torch.long))


def trained(seed=0, steps=3):
    torch.manual_seed(seed)
    net = Net()
    opt = torch.optim.Adam(net.parameters(), lr=1e-2)
    for _ in range(steps):
        opt.zero_grad()
        net.norm(net.body(torch.randn(8, 4))).pow(2).mean().backward()
        opt.step()
        net.count += 1
    return net, opt


def fresh():
    torch.manual_seed(123)
    net = Net()
    return net, torch.optim.Adam(net.parameters(), lr=1e-2)


class Evil:
    """Unpickling this creates the marker file (what a malicious checkpoint would do)."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (builtins.open, (self.marker, "w"))


# ----------------------------------------------------------------------------- round trip
def test_round_trip_modules_adam_state_and_rng(tmp_path):
    net, opt = trained()
    state = {"config": {"lr": 1e-2, "betas": (0.9, 0.999)}, "counters": {"env_steps": 1234}, "nan": float("nan"),
             "replay_rng": np.random.default_rng(5).bit_generator.state, "arr": np.arange(3)}
    random.seed(1)
    np.random.seed(2)
    torch.manual_seed(3)
    path = save_checkpoint(tmp_path, 1234, {"net": net}, {"opt": opt}, {"ema": torch.arange(4.0)}, state)
    assert sorted(os.listdir(path)) == ["extra.safetensors", "model.safetensors", "optim.safetensors", "state.json"]
    assert (tmp_path / "latest").read_text().strip() == path.name
    draws = (random.random(), np.random.rand(), torch.rand(3))

    net2, opt2 = fresh()
    out = load_checkpoint(tmp_path, {"net": net2}, {"opt": opt2})
    assert out["step"] == 1234 and out["path"] == path
    for (k, a), b in zip(net.state_dict().items(), net2.state_dict().values()):
        assert torch.equal(a, b), k
    s1, s2 = opt.state_dict(), opt2.state_dict()
    assert s1["param_groups"] == s2["param_groups"]
    for pid in s1["state"]:
        for k in s1["state"][pid]:
            assert torch.equal(s1["state"][pid][k], s2["state"][pid][k]), (pid, k)
    st = out["state"]
    assert st["config"]["betas"] == (0.9, 0.999) and st["counters"]["env_steps"] == 1234 and np.isnan(st["nan"])
    assert st["replay_rng"] == np.random.default_rng(5).bit_generator.state
    np.testing.assert_array_equal(st["arr"], np.arange(3))
    assert torch.equal(out["extra_tensors"]["ema"], torch.arange(4.0))

    random.seed(99), np.random.seed(99), torch.manual_seed(99)
    restore_rng(out)
    assert (random.random(), np.random.rand()) == draws[:2] and torch.equal(torch.rand(3), draws[2])

    # an identical next optimisation step on both copies gives identical parameters
    x = torch.randn(8, 4)
    for n, o in ((net, opt), (net2, opt2)):
        o.zero_grad()
        n.norm(n.body(x)).pow(2).mean().backward()
        o.step()
    for a, b in zip(net.parameters(), net2.parameters()):
        assert torch.equal(a, b)


def test_resolves_run_dir_checkpoint_dir_and_latest_file_and_prunes(tmp_path):
    net, opt = trained()
    for step in (10, 20, 30, 40):
        save_checkpoint(tmp_path, step, {"net": net}, {"opt": opt}, state={"s": step}, keep=2)
    assert [s for s, _ in list_checkpoints(tmp_path)] == [30, 40]
    assert latest_checkpoint(tmp_path).name == "ckpt_000000040"
    for p in (tmp_path, tmp_path / "latest", tmp_path / "ckpt_000000030"):
        n2, o2 = fresh()
        # by the name only: the tmp path itself may hold "30" (pytest's 30th session dir: pytest-30)
        assert load_checkpoint(p, {"net": n2}, {"opt": o2})["state"]["s"] == (30 if p.name == "ckpt_000000030" else 40)
    assert latest_checkpoint(tmp_path / "empty") is None


def test_kill_mid_save_leaves_previous_checkpoint_and_latest(tmp_path, monkeypatch):
    net, opt = trained()
    save_checkpoint(tmp_path, 100, {"net": net}, {"opt": opt}, state={"s": 100})
    calls = []
    real = ckpt_mod._serialize

    def dying(tensors):
        calls.append(1)
        if len(calls) == 2:  # after model.safetensors, while writing optim.safetensors
            raise KeyboardInterrupt("SIGKILL stand-in")
        return real(tensors)

    monkeypatch.setattr(ckpt_mod, "_serialize", dying)
    with pytest.raises(KeyboardInterrupt):
        save_checkpoint(tmp_path, 200, {"net": net}, {"opt": opt}, state={"s": 200})
    monkeypatch.undo()
    assert (tmp_path / "latest").read_text().strip() == "ckpt_000000100"
    assert sorted(os.listdir(tmp_path)) == ["ckpt_000000100", "latest"]  # no half checkpoint, no temp dir
    n2, o2 = fresh()
    assert load_checkpoint(tmp_path, {"net": n2}, {"opt": o2})["state"]["s"] == 100
    # a leftover temporary from a real SIGKILL is cleaned by the next save and never loaded
    (tmp_path / ".ckpt_000000300.tmp-abc").mkdir()
    save_checkpoint(tmp_path, 300, {"net": net}, {"opt": opt})
    assert not (tmp_path / ".ckpt_000000300.tmp-abc").exists()


# ----------------------------------------------------------------------------- hostile files
def _retable(ckpt_dir, fname):
    """Make state.json's size/sha256 match a replaced file so the safetensors parser itself is hit."""
    doc = json.loads((ckpt_dir / "state.json").read_text())
    data = (ckpt_dir / fname).read_bytes()
    doc["files"][fname] = {"bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}
    (ckpt_dir / "state.json").write_text(json.dumps(doc))


@pytest.mark.parametrize("fname", ["model.safetensors", "optim.safetensors", "extra.safetensors", "state.json"])
@pytest.mark.parametrize("writer", ["pickle", "torch.save"])
def test_malicious_pickle_is_refused_and_never_executed(tmp_path, fname, writer):
    marker = tmp_path / "pwned"
    probe = tmp_path / "probe"
    pickle.loads(pickle.dumps(Evil(probe)))  # the payload is live: unpickling creates the file
    assert probe.exists()
    net, opt = trained()
    path = save_checkpoint(tmp_path / "run", 1, {"net": net}, {"opt": opt})
    if writer == "pickle":
        (path / fname).write_bytes(pickle.dumps({"weights": Evil(marker)}))
    else:
        torch.save({"weights": Evil(marker)}, path / fname)
    for retable in (False, True):
        if retable and fname != "state.json":
            _retable(path, fname)
        n2, o2 = fresh()
        with pytest.raises(CheckpointError) as ei:
            load_checkpoint(tmp_path / "run", {"net": n2}, {"opt": o2})
        assert fname in str(ei.value)
        assert not marker.exists()


def test_random_bytes_and_truncation_name_the_file(tmp_path):
    net, opt = trained()
    path = save_checkpoint(tmp_path, 1, {"net": net}, {"opt": opt})
    good = (path / "model.safetensors").read_bytes()
    for data in (os.urandom(len(good)), good[: len(good) // 2]):
        (path / "model.safetensors").write_bytes(data)
        with pytest.raises(CheckpointError, match="model.safetensors"):
            load_checkpoint(path, {"net": fresh()[0]}, {})
        _retable(path, "model.safetensors")
        with pytest.raises(CheckpointError, match="model.safetensors.*not a valid safetensors"):
            load_checkpoint(path, {"net": fresh()[0]}, {}, strict=False)
    (path / "state.json").write_bytes(os.urandom(200))
    with pytest.raises(CheckpointError, match="state.json"):
        load_checkpoint(path, {"net": fresh()[0]}, {})
    (tmp_path / "latest").write_text("ckpt_000000999\n")
    with pytest.raises(CheckpointError, match="latest.*ckpt_000000999"):
        load_checkpoint(tmp_path, {}, {})
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "nope", {}, {})


def test_foreign_model_missing_unexpected_keys_and_wrong_shapes(tmp_path):
    net, opt = trained()
    save_checkpoint(tmp_path, 1, {"net": net}, {"opt": opt})
    wide = Net(hidden=7)
    before = {k: v.clone() for k, v in wide.state_dict().items()}
    with pytest.raises(CheckpointError, match=r"model.safetensors.*net/body\.0\.weight.*shape"):
        load_checkpoint(tmp_path, {"net": wide})
    assert all(torch.equal(before[k], v) for k, v in wide.state_dict().items())  # untouched

    class Extra(Net):
        def __init__(self):
            super().__init__()
            self.head = torch.nn.Linear(2, 1)

    with pytest.raises(CheckpointError, match=r"missing key net/head\.weight"):
        load_checkpoint(tmp_path, {"net": Extra()})
    fewer = Net()
    del fewer.count  # drop the buffer: the file has one key more than the module
    with pytest.raises(CheckpointError, match=r"unexpected key net/count"):
        load_checkpoint(tmp_path, {"net": fewer})
    with pytest.raises(CheckpointError, match="'actor' is not in the checkpoint"):
        load_checkpoint(tmp_path, {"actor": Net()}, strict=False)
    with pytest.raises(CheckpointError, match="optimizers"):
        load_checkpoint(tmp_path, {"net": Net()})  # strict: the saved optimiser was not given
    other_opt = torch.optim.Adam([torch.nn.Parameter(torch.zeros(3))])
    with pytest.raises(CheckpointError, match="optim.safetensors.*parameter groups"):
        load_checkpoint(tmp_path, {"net": Net()}, {"opt": other_opt})


# ----------------------------------------------------------------------------- atomic helpers
def test_atomic_helpers_replace_or_leave_untouched(tmp_path):
    target = tmp_path / "a" / "f.json"
    atomic_write_json(target, {"x": 1})
    assert json.loads(target.read_text()) == {"x": 1}
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            tmp.write_text("partial")
            raise RuntimeError("boom")
    assert json.loads(target.read_text()) == {"x": 1}
    assert os.listdir(target.parent) == ["f.json"]
    with pytest.raises(ValueError):
        atomic_write_json(target, {"x": float("nan")})  # strict JSON only
    atomic_write_text(target, "hello")
    assert target.read_text() == "hello"
    d = tmp_path / "dir"
    with atomic_dir(d) as tmp:
        (tmp / "one").write_text("1")
    with pytest.raises(RuntimeError):
        with atomic_dir(d) as tmp:
            (tmp / "two").write_text("2")
            raise RuntimeError
    assert os.listdir(d) == ["one"] and sorted(os.listdir(tmp_path)) == ["a", "dir"]
    with atomic_dir(d) as tmp:  # replacing an existing directory
        (tmp / "three").write_text("3")
    assert os.listdir(d) == ["three"] and sorted(os.listdir(tmp_path)) == ["a", "dir"]


def test_json_safe_writes_undefined_rates_as_null(tmp_path):
    import json

    from dreamer_sac.utils.atomic import json_safe

    target = tmp_path / "eval.json"
    atomic_write_json(target, json_safe({"collision_per_km": float("nan"), "x": [1.0, float("inf")], "n": 3}))
    assert json.loads(target.read_text()) == {"collision_per_km": None, "x": [1.0, None], "n": 3}
