"""The one place that names the files of a run directory.

    RUN/config.json              resolved config (written before training starts)
    RUN/run_info.json            resolved precision and device of the latest start
    RUN/metrics.jsonl            train/ and eval/ metrics, one JSON object per line
    RUN/tb/                      TensorBoard events (same names)
    RUN/checkpoints/ckpt_*/      safetensors weights + optimiser state + counters/RNG (latest -> newest)
    RUN/replay/                  the real replay, chunked (for --resume)
    RUN/best/ckpt_*/             train.val_every: the policy with the best validation return (weights only)
    RUN/selection.json           train.val_every: every validation and which one is best
    RUN/train_summary.json       counters and the final evaluation
    RUN/eval_<label>.json/.md    `dreamer-sac eval` results (.gif with --video)
    RUN/imagine_<label>.gif      `dreamer-sac imagine` (+ .json beside it)

    run = RunDir("runs/mine"); run.config; run.eval_json("test"); run.eval_jsons()
"""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import List, Union


class RunDir:
    CONFIG = "config.json"
    RUN_INFO = "run_info.json"
    METRICS = "metrics.jsonl"
    TENSORBOARD = "tb"
    CHECKPOINTS = "checkpoints"
    REPLAY = "replay"
    SUMMARY = "train_summary.json"
    BEST = "best"
    SELECTION = "selection.json"
    EVAL_PREFIX = "eval_"
    IMAGINE_PREFIX = "imagine_"
    # subdirectories that hold no run-level log (the report does not look inside them)
    INTERNAL_DIRS = (CHECKPOINTS, REPLAY, TENSORBOARD, BEST)

    def __init__(self, path: Union[str, Path, "RunDir"]):
        self.path = Path(path.path if isinstance(path, RunDir) else path)

    def __repr__(self) -> str:
        return f"RunDir({str(self.path)!r})"

    def __fspath__(self) -> str:
        return str(self.path)

    # ---- fixed files
    @property
    def config(self) -> Path:
        return self.path / self.CONFIG

    @property
    def run_info(self) -> Path:
        return self.path / self.RUN_INFO

    @property
    def metrics(self) -> Path:
        return self.path / self.METRICS

    @property
    def tensorboard(self) -> Path:
        return self.path / self.TENSORBOARD

    @property
    def checkpoints(self) -> Path:
        return self.path / self.CHECKPOINTS

    @property
    def replay(self) -> Path:
        return self.path / self.REPLAY

    @property
    def summary(self) -> Path:
        return self.path / self.SUMMARY

    @property
    def best(self) -> Path:
        return self.path / self.BEST

    @property
    def selection(self) -> Path:
        return self.path / self.SELECTION

    # ---- per-evaluation files
    def eval_json(self, label: str) -> Path:
        return self.path / f"{self.EVAL_PREFIX}{label}.json"

    def eval_markdown(self, label: str) -> Path:
        return self.path / f"{self.EVAL_PREFIX}{label}.md"

    def eval_video(self, label: str) -> Path:
        return self.path / f"{self.EVAL_PREFIX}{label}.gif"

    def imagine_video(self, label: str) -> Path:
        return self.path / f"{self.IMAGINE_PREFIX}{label}.gif"

    def eval_jsons(self) -> List[Path]:
        return sorted(self.path.glob(f"{self.EVAL_PREFIX}*.json"))

    def eval_videos(self) -> List[Path]:
        return sorted(self.path.glob(f"{self.EVAL_PREFIX}*.gif"))

    def imagine_videos(self) -> List[Path]:
        return sorted(self.path.glob(f"{self.IMAGINE_PREFIX}*.gif"))

    @classmethod
    def eval_label(cls, path: Path) -> str:
        """``eval_test.json`` -> ``test``; ``imagine_test.gif`` -> ``test``."""
        stem = Path(path).stem
        for prefix in (cls.EVAL_PREFIX, cls.IMAGINE_PREFIX):
            if stem.startswith(prefix):
                return stem[len(prefix):]
        return stem

    # ---- the directory as a whole
    def holds_run(self) -> bool:
        """A run was started here (its config or a checkpoint directory exists)."""
        return self.config.exists() or self.checkpoints.exists()

    def clear(self) -> None:
        """Delete the directory and everything in it (starting afresh with --overwrite)."""
        shutil.rmtree(self.path)
