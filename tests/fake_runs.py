"""Run directories without training (an untrained agent's checkpoint), for tests of the commands
that read runs: seconds, no simulator."""

from __future__ import annotations

from pathlib import Path

from dreamer_sac.training.checkpoint import save_checkpoint
from dreamer_sac.utils.atomic import atomic_write_json


def make_untrained_run(path: Path, algo: str = "dreamer-sac", preset: str = "debug", sets=(), step: int = 7) -> Path:
    """``path``/config.json + checkpoints/ckpt_<step>/ as the trainer writes them."""
    import dreamer_sac

    cfg = dreamer_sac.make_config(algo, preset, list(sets), device="cpu")
    agent = dreamer_sac.build_agent(cfg)
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    atomic_write_json(path / "config.json", cfg.to_dict())
    save_checkpoint(path / "checkpoints", step, {"agent": agent}, agent.optimizers(), agent.extra_state(),
                    {"config": cfg.to_dict(), "counters": {"step": step}}, keep=1)
    return path
