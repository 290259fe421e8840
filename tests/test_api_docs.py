"""docs/api.md's example runs as written (issue 14): the public API end to end on the debug preset."""

from __future__ import annotations

import re
import subprocess
import sys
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


@pytest.mark.slow
def test_api_example_runs(tmp_path):
    proc = subprocess.run([sys.executable, "-c", _example()], cwd=tmp_path, capture_output=True, text=True,
                          timeout=900)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    out = proc.stdout
    assert "trained 60 env steps" in out and "predicted reward" in out and "CSC [5000, 5001]" in out
    assert "ALSA" not in proc.stderr
