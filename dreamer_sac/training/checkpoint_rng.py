"""Global RNG states in a checkpoint: python, numpy (legacy global) and torch (CPU + initialised
CUDA). Part of :mod:`dreamer_sac.training.checkpoint`, which re-exports both functions."""

from __future__ import annotations

import random
from typing import Any, Dict, Mapping

import numpy as np
import torch


def capture_rng() -> Dict[str, Any]:
    """Python, numpy (legacy global) and torch (CPU + initialised CUDA) RNG states."""
    np_state = np.random.get_state(legacy=False)
    np_state = {
        "bit_generator": np_state["bit_generator"],
        "state": {"key": [int(x) for x in np_state["state"]["key"]], "pos": int(np_state["state"]["pos"])},
        "has_gauss": int(np_state["has_gauss"]),
        "gauss": float(np_state["gauss"]),
    }
    out: Dict[str, Any] = {"python": random.getstate(), "numpy": np_state, "torch": torch.get_rng_state()}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        out["cuda"] = list(torch.cuda.get_rng_state_all())
    return out


def restore_rng(state: Mapping[str, Any]) -> None:
    """Put back the RNG states of a loaded checkpoint (the dict from :func:`load_checkpoint`, or its
    ``"rng"`` entry). CUDA states are restored only where CUDA is available."""
    rng = state.get("rng", state)
    if rng is None:
        raise ValueError("checkpoint holds no RNG state (saved with include_rng=False)")
    if "python" in rng:
        v = rng["python"]
        random.setstate((v[0], tuple(v[1]), v[2]))
    if "numpy" in rng:
        s = rng["numpy"]
        np.random.set_state(
            {
                "bit_generator": s["bit_generator"],
                "state": {"key": np.asarray(s["state"]["key"], dtype=np.uint32), "pos": int(s["state"]["pos"])},
                "has_gauss": int(s["has_gauss"]),
                "gauss": float(s["gauss"]),
            }
        )
    if "torch" in rng:
        torch.set_rng_state(rng["torch"].to(torch.uint8).cpu())
    if rng.get("cuda") and torch.cuda.is_available():
        states = list(rng["cuda"])[: torch.cuda.device_count()]
        for i, s in enumerate(states):
            torch.cuda.set_rng_state(s.to(torch.uint8).cpu(), device=i)
