"""The ``dreamer-sac`` command line.

    dreamer-sac env-check [--scenarios train|test|long] [--steps N] [--set env.key=value ...]
    dreamer-sac train --algo {dreamer-sac,dreamerv3,sac,ppo} --preset {paper,cpu,debug} [--set key=value ...]
                      [--seed N] [--out DIR] [--minutes M] [--resume DIR]
    dreamer-sac eval RUN_OR_CHECKPOINT --scenarios {train,test,val,long} [--best] [--episodes N] [--seeds 5000-5049]
                     [--map CCC] [--traffic-density 0.3] [--set env.KEY=VALUE] [--set env.metadrive.KEY=VALUE]
    dreamer-sac imagine RUN_OR_CHECKPOINT [--scenarios test] [--scenario 0] [--context 5] [--horizon 30]
    dreamer-sac experiment {compare,horizon,ablation,bias} --preset {cpu,paper,debug} --seeds N --out DIR
    dreamer-sac report DIR
    dreamer-sac config [--algo ...] [--preset ...] [--set ...]   (print the resolved config and every field's help)

Every error in a flag or config value is reported once, naming it, before any work starts. Every
expected error (bad config or flag, missing/corrupt checkpoint, simulator failure) ends in one line
on stderr and a non-zero exit, no traceback (``DREAMER_SAC_TRACEBACK=1`` shows it).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from typing import List, Optional, Sequence


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one clear line instead of a usage dump
        self.exit(2, f"dreamer-sac: error: {message}\n(see `dreamer-sac {self.prog.split()[-1]} --help`)\n"
                     if " " in self.prog else f"dreamer-sac: error: {message}\n")


def _add_config_args(p: argparse.ArgumentParser, algo_default: Optional[str] = "dreamer-sac") -> None:
    from dreamer_sac.presets import ALGOS, PRESETS

    p.add_argument("--algo", default=algo_default, choices=ALGOS, help="algorithm to train")
    p.add_argument("--preset", default="cpu", choices=sorted(PRESETS), help="named hyperparameter preset")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override one config field, e.g. --set dreamer_sac.horizon=10 (repeatable; "
                        "`dreamer-sac config` lists every key)")
    p.add_argument("--seed", type=int, default=None, help="random seed (default: config seed)")
    p.add_argument("--device", default=None, help="torch device: auto, cpu, cuda, cuda:1 ...")


def build_parser() -> argparse.ArgumentParser:
    """The parser; every list of choices comes from its registry (algorithms, presets, scenario sets,
    experiment grids), so a registration shows up here without editing this file."""
    from dreamer_sac.envs.config import SCENARIO_SETS
    from dreamer_sac.experiments.grid import EXPERIMENTS
    from dreamer_sac.presets import PRESETS

    sets = list(SCENARIO_SETS)
    parser = _Parser(prog="dreamer-sac", description="Dreamer-SAC and its baselines on the MetaDrive CC task.")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    p = sub.add_parser("env-check", help="print the task's configuration, spaces and measured steps/s")
    p.add_argument("--scenarios", default="train", choices=sets)
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--policy", default="lane", choices=["lane", "random"])
    p.add_argument("--set", action="append", default=[], metavar="env.KEY=VALUE")
    p.add_argument("--json", action="store_true", help="print JSON instead of text")

    p = sub.add_parser("train", help="train an agent")
    _add_config_args(p)
    p.add_argument("--out", default=None, help="run directory (default runs/<algo>-<preset>-seed<N>)")
    p.add_argument("--minutes", type=float, default=None, help="wall-clock budget; stops early when reached")
    p.add_argument("--resume", default=None, metavar="DIR", help="continue the run in DIR from its last checkpoint")
    p.add_argument("--overwrite", action="store_true", help="start afresh even if --out holds a run")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")

    p = sub.add_parser("eval", help="evaluate a run or checkpoint with the deterministic policy")
    p.add_argument("path", help="run directory or checkpoint directory")
    p.add_argument("--scenarios", default="test", choices=sets,
                   help="scenario set to start from (its map seeds and road; the flags below change them)")
    p.add_argument("--episodes", type=int, default=None, help="episodes (default: one per scenario of the set)")
    p.add_argument("--seeds", default=None, metavar="A-B", help="map seeds to drive, inclusive, e.g. 5000-5049")
    p.add_argument("--map", default=None, metavar="BLOCKS", help="MetaDrive block sequence of the road, e.g. CCC or SCrX")
    p.add_argument("--traffic-density", type=float, default=None, help="MetaDrive traffic density (task: 0.1)")
    p.add_argument("--set", action="append", default=[], metavar="env.KEY=VALUE",
                   help="override any env.* field, or a MetaDrive option with env.metadrive.KEY=VALUE (repeatable)")
    p.add_argument("--name", default=None, help="names the output files eval_<name>.json/.md/.gif "
                                                 "(default: the set, plus the overrides when there are any)")
    p.add_argument("--video", action="store_true", help="also write a GIF of the first episode")
    p.add_argument("--stochastic", action="store_true",
                   help="act with the sampled (exploring) policy instead of the deterministic one, for analysis; "
                        "the output files get the suffix _stochastic")
    p.add_argument("--best", action="store_true",
                   help="evaluate the run's validation-selected policy (RUN/best/, from train.val_every) instead of "
                        "its newest checkpoint; the output files get the suffix _best")
    p.add_argument("--selected", action="store_true",
                   help="evaluate the policy the run reports: RUN/best/ where it was trained with train.val_every, "
                        "else its newest checkpoint (files named as without the flag; the JSON's checkpoint_kind says "
                        "which); `dreamer-sac experiment` evaluates this way")
    p.add_argument("--out", default=None, help="where to write eval JSON/markdown (default: the run directory)")
    p.add_argument("--workers", type=int, default=None,
                   help="simulator worker processes driving the episodes side by side (default: the run's "
                        "train.eval_workers); the deterministic policy's results are those of one worker")
    p.add_argument("--threads", type=int, default=None,
                   help="torch CPU threads for acting (default: the run's train.threads rule; give 1 when several "
                        "evaluations share the cores)")
    p.add_argument("--device", default=None)

    p = sub.add_parser("imagine", help="GIF of real top-down frames above the world model's open-loop predictions")
    p.add_argument("path", help="run directory or checkpoint directory (dreamer-sac or dreamerv3)")
    p.add_argument("--scenarios", default="test", choices=sets)
    p.add_argument("--scenario", type=int, default=0, help="index of the scenario in the set (0-based)")
    p.add_argument("--context", type=int, default=5, help="real observations the model filters before imagining")
    p.add_argument("--horizon", type=int, default=30, help="open-loop steps imagined under the real actions")
    p.add_argument("--fps", type=int, default=5)
    p.add_argument("--out", default=None, help="GIF path (default RUN/imagine_<set>.gif, plus a .json beside it)")
    p.add_argument("--device", default=None)

    p = sub.add_parser("experiment", help="run one of the paper's experiment grids")
    p.add_argument("name", choices=list(EXPERIMENTS))
    p.add_argument("--preset", default="cpu", choices=sorted(PRESETS))
    p.add_argument("--seeds", default="3", help="a count (3: seeds 0-2), a range (10-12) or a list (10,11,12)")
    p.add_argument("--out", required=True)
    p.add_argument("--backend", default="local", choices=["local", "ray"])
    p.add_argument("--address", default=None, help="Ray cluster address (with --backend ray)")
    p.add_argument("--workers", type=int, default=1, help="local worker processes running grid cells")
    p.add_argument("--minutes", type=float, default=None, help="wall-clock budget per training run")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--episodes", type=int, default=None, help="evaluation episodes per run")
    p.add_argument("--run", default=None, help="(bias) trained run directory to analyse")

    p = sub.add_parser("report", help="write report.md with every figure and table from the logs in DIR")
    p.add_argument("dir")

    p = sub.add_parser("config", help="print the resolved config and every field's help")
    _add_config_args(p)
    return parser


def _expected_errors() -> tuple:
    """Exception classes that are a user's problem, reported in one line: the ones of modules that
    are already imported (an exception of a module never imported cannot have been raised)."""
    from dreamer_sac.config import ConfigError

    found = [ConfigError]
    for module, name in (("dreamer_sac.training.checkpoint", "CheckpointError"),
                         ("dreamer_sac.envs.driving", "EnvironmentError_"),
                         ("dreamer_sac.envs.workers", "WorkerError"),
                         ("dreamer_sac.training.loop", "TrainingStopped")):
        cls = getattr(sys.modules.get(module), name, None)
        if cls is not None:
            found.append(cls)
    return tuple(found)


def _one_line(exc: BaseException) -> str:
    lines = [line for line in str(exc).splitlines() if line.strip()]
    return lines[0] if lines else type(exc).__name__


def metadrive_sets(sets: Sequence[str], prefix: str = "env.") -> List[str]:
    """Fold ``env.metadrive.KEY=VALUE`` items into one ``env.metadrive=<JSON>`` item, the values
    checked against MetaDrive's own config keys and typed like MetaDrive's defaults. The generic
    ``--set`` machinery cannot address keys inside a dict field; this is what reaches it."""
    from dreamer_sac.config import ConfigError
    from dreamer_sac.envs.config import check_metadrive_options

    head = f"{prefix}metadrive."
    rest, options = [], {}
    for item in sets:
        key, sep, value = item.partition("=")
        key = key.strip()
        if key.startswith(head) and sep:
            options[key[len(head):]] = value.strip()
        elif key == f"{prefix}metadrive" and sep:
            try:
                options.update(json.loads(value))
            except (json.JSONDecodeError, TypeError, ValueError):
                raise ConfigError(f"--set {item}: expected a JSON object, or set one key with "
                                  f"{head}KEY=VALUE") from None
        else:
            rest.append(item)
    if options:
        rest.append(f"{prefix}metadrive=" + json.dumps(check_metadrive_options(options)))
    return rest


def main(argv: Optional[List[str]] = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return _dispatch(args)
    except KeyboardInterrupt:
        print("dreamer-sac: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:
        expected = _expected_errors()
        if not isinstance(exc, expected) or os.environ.get("DREAMER_SAC_TRACEBACK"):
            raise
        from dreamer_sac.config import ConfigError

        kind = "config error" if isinstance(exc, ConfigError) else "error"
        print(f"dreamer-sac: {kind}: {_one_line(exc)}", file=sys.stderr)
        return 2 if isinstance(exc, ConfigError) else 1


# command -> module whose main(args) runs it
_COMMAND_MODULES = {
    "train": "dreamer_sac.commands.train",
    "eval": "dreamer_sac.commands.evaluate",
    "imagine": "dreamer_sac.experiments.imagination",
    "experiment": "dreamer_sac.experiments.grid",
    "report": "dreamer_sac.experiments.report",
}


def _dispatch(args) -> int:
    if args.command in ("train", "config") and getattr(args, "set", None):
        args.set = metadrive_sets(args.set)
    if args.command == "env-check":
        from dreamer_sac import envcheck

        args.set = metadrive_sets([s[4:] if s.startswith("env.") else s for s in args.set], prefix="")
        return envcheck.main(args)
    if args.command in _COMMAND_MODULES:  # imported lazily: `dreamer-sac --help` stays fast
        import importlib

        return importlib.import_module(_COMMAND_MODULES[args.command]).main(args)
    if args.command == "config":
        from dreamer_sac.presets import print_config, resolve

        print_config(resolve(args.algo, args.preset, args.set, seed=args.seed, device=args.device))
        return 0
    return 1


if __name__ == "__main__":
    sys.exit(main())
