"""docs/api.md's example runs as written (issue 14): the public API end to end on the debug preset."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import warnings
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _example() -> str:
    text = (ROOT / "docs" / "api.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, flags=re.S)
    assert blocks, "docs/api.md has no python example"
    return blocks[0]


def test_every_public_name_is_documented():
    import dreamer_sac

    text = (ROOT / "docs" / "api.md").read_text()
    for name in dreamer_sac.__all__:
        if name != "__version__":
            assert f"`{name}" in text, name
            assert getattr(dreamer_sac, name).__doc__ or name == "ENV_ID"
    example = _example()
    for name in ("make_config", "train", "load", "make_env", "Policy", "imagine", "evaluate"):
        assert f"dreamer_sac.{name}(" in example, name


def _run_example(cwd: Path) -> subprocess.CompletedProcess:
    # unbuffered, with faulthandler: a native crash shows the Python stack and every line printed before it
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "PYTHONFAULTHANDLER": "1"}
    return subprocess.run([sys.executable, "-c", _example()], cwd=cwd, capture_output=True, text=True,
                          timeout=900, env=env)


@pytest.mark.simulator
def test_api_example_runs(tmp_path):
    proc = _run_example(tmp_path)
    if proc.returncode < 0:
        # Killed by a signal: CI saw one SIGSEGV (stop 21, after the training line; it passed in the
        # CI runs before, and 0 of 12 reruns here reproduce it). A native crash of the simulator's
        # Panda3D/Bullet is not a failure of the API, so it gets one retry; a Python error never
        # does, and two crashes in a row fail with both stacks.
        first = f"first run killed by signal {-proc.returncode}:\n{proc.stdout[-2000:]}{proc.stderr[-4000:]}\n"
        warnings.warn(first)
        (tmp_path / "retry").mkdir()
        proc = _run_example(tmp_path / "retry")
    else:
        first = ""
    assert proc.returncode == 0, first + proc.stdout[-3000:] + proc.stderr[-3000:]
    out = proc.stdout
    assert "trained 60 env steps" in out and "predicted reward" in out and "CSC [5000, 5001]" in out
    assert "ALSA" not in proc.stderr
