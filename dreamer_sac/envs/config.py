"""Configuration of the paper's driving task (Sec. 4.1) on MetaDrive 0.4.3."""

from __future__ import annotations

import json

from dataclasses import dataclass, field
from typing import Any, Dict, Mapping, Optional, Tuple

from dreamer_sac.envs.kinds import EnvKinds, declared_reward_parts

# Scenario sets: a scenario index is a MetaDrive map seed. The four ranges never overlap, and the
# `long` set uses a different block sequence, so no map is shared between sets (tested).
SCENARIO_SETS: Dict[str, Tuple[int, int]] = {
    "train": (0, 10),  # the paper's 10 training scenarios
    "test": (1000, 50),  # 50 distinct held-out scenarios
    "val": (500, 20),  # 20 more held-out scenarios that choose a policy (train.val_every), never score it
    "long": (2000, 50),  # 50 unseen scenarios on a ~3x longer road (generalisation table)
    "fresh": (3000, 50),  # 50 more CC maps that no decision has used: they only report (docs/experiments.md)
}

# MetaDrive 0.4.3's block letters (PGBlockDistConfig, "v2"; a test compares with the installed
# package), so a bad block sequence fails before the simulator starts.
BLOCK_LETTERS: Dict[str, str] = {
    "S": "Straight", "C": "Curve", "r": "InRampOnStraight", "R": "OutRampOnStraight", "X": "StdInterSection",
    "T": "StdTInterSection", "O": "Roundabout", "f": "InFork", "F": "OutFork", "y": "Merge", "Y": "Split",
    "P": "ParkingLot", "$": "TollGate", "B": "Bidirection", "U": "StdInterSectionWithUTurn",
}

# MetaDrive options this package sets itself from EnvConfig / the scenario set: `env.metadrive` may
# not override them (the value names the field to use instead).
MANAGED_METADRIVE_KEYS: Dict[str, str] = {
    "map": "env.map (or eval --map)", "map_config": "env.map (a block sequence)",
    "traffic_density": "env.traffic_density (or eval --traffic-density)", "horizon": "env.horizon",
    "decision_repeat": "env.decision_repeat", "start_seed": "the scenario set (eval --seeds A-B)",
    "num_scenarios": "the scenario set (eval --seeds A-B)", "use_render": "env.image_source",
    "image_observation": "env.image_source", "sensors": "env.image_source", "agent_observation": "env.image_source",
    "norm_pixel": "env.image_source", "stack_size": "env.image_source",
}


def check_block_sequence(blocks: str, where: str = "env.map") -> None:
    """A MetaDrive block sequence such as ``CC`` or ``SCrX``; an unknown letter is a ConfigError."""
    from dreamer_sac.config import ConfigError

    if not isinstance(blocks, str) or not blocks:
        raise ConfigError(f"{where}={blocks!r}: must be a MetaDrive block sequence such as 'CC'")
    bad = sorted({b for b in blocks if b not in BLOCK_LETTERS})
    if bad:
        known = ", ".join(f"{k}={v}" for k, v in BLOCK_LETTERS.items())
        raise ConfigError(f"{where}={blocks!r}: unknown block letter(s) {''.join(bad)!r}; MetaDrive's blocks are {known}")


def parse_seed_range(text: str) -> Tuple[int, int]:
    """``"5000-5049"`` (inclusive) or ``"7"`` -> (start_seed, num_scenarios); ConfigError otherwise."""
    from dreamer_sac.config import ConfigError

    raw = str(text).strip()
    parts = raw.split("-")
    try:
        if len(parts) == 1:
            lo = hi = int(parts[0])
        elif len(parts) == 2:
            lo, hi = int(parts[0]), int(parts[1])
        else:
            raise ValueError
    except ValueError:
        raise ConfigError(f"--seeds {text!r}: expected an inclusive range of map seeds such as 5000-5049 "
                          f"(or one seed)") from None
    if lo < 0 or hi < lo:
        raise ConfigError(f"--seeds {text!r}: need 0 <= first <= last (got first {lo}, last {hi})")
    return lo, hi - lo + 1


@dataclass(frozen=True)
class ScenarioSet:
    """What an environment drives on: ``num_scenarios`` map seeds from ``start_seed`` on road
    ``map`` (None: the config's ``map``, or ``long_map`` for the set named ``long``)."""

    name: str
    start_seed: int
    num_scenarios: int
    map: Optional[str] = None

    @classmethod
    def named(cls, name: str, map: Optional[str] = None) -> "ScenarioSet":
        from dreamer_sac.config import ConfigError

        if name not in SCENARIO_SETS:
            raise ConfigError(f"--scenarios {name!r}: allowed values are {sorted(SCENARIO_SETS)}")
        start, count = SCENARIO_SETS[name]
        return cls(name, start, count, map)

    def road(self, cfg: "EnvConfig") -> str:
        if self.map is not None:
            return self.map
        return cfg.long_map if self.name == "long" else cfg.map

    @property
    def seeds(self) -> Tuple[int, int]:
        """Inclusive (first, last) map seed."""
        return self.start_seed, self.start_seed + self.num_scenarios - 1

    def pick(self, rng, options: Optional[dict] = None) -> int:
        """The scenario index of a reset: ``options["scenario"]`` (0-based, checked) if given, else
        uniform from ``rng`` (the env's ``np_random``). Shared by every environment of the task."""
        if options and "scenario" in options:
            index = int(options["scenario"])
            if not 0 <= index < self.num_scenarios:
                raise ValueError(f"scenario {index} is outside the {self.name!r} set (0..{self.num_scenarios - 1})")
            return index
        return int(rng.integers(self.num_scenarios))

    def start(self, rng, random_start: float, options: Optional[dict] = None) -> Optional[float]:
        """Where a reset starts, as a fraction of the startable route (0 = its beginning), or None
        for the route's own start. ``options["start"]`` (a fraction in [0, 1]) forces it on any set;
        otherwise only the ``train`` set starts at random, with probability ``random_start``
        (``env.random_start``), uniform along the route. ``rng`` is drawn from only when
        ``random_start > 0``, so a config without random starts keeps its reset stream."""
        if options and options.get("start") is not None:
            fraction = float(options["start"])
            if not 0.0 <= fraction <= 1.0:
                raise ValueError(f"start={fraction}: a fraction of the route in [0, 1]")
            return fraction
        if self.name != "train" or random_start <= 0.0:
            return None
        if rng.random() >= random_start:
            return None
        return float(rng.random())


def as_scenario_set(scenarios) -> ScenarioSet:
    """A set name (``train``/``test``/``val``/``long``) or a :class:`ScenarioSet` -> ScenarioSet."""
    if isinstance(scenarios, ScenarioSet):
        return scenarios
    if isinstance(scenarios, str) and scenarios in SCENARIO_SETS:
        return ScenarioSet.named(scenarios)
    raise ValueError(f"scenarios={scenarios!r}: allowed values are {sorted(SCENARIO_SETS)} or a ScenarioSet")


def metadrive_default_config() -> Mapping[str, Any]:
    """MetaDrive's own default config (imports MetaDrive, ~4 s the first time; starts nothing)."""
    from metadrive.envs.metadrive_env import MetaDriveEnv

    return MetaDriveEnv.default_config()


def _coerce_like(value: Any, default: Any, where: str) -> Any:
    from dreamer_sac.config import ConfigError, _coerce

    if not isinstance(value, str):
        return value
    text = value.strip()
    if isinstance(default, bool):
        return _coerce(text, bool, where)
    if isinstance(default, int):
        return _coerce(text, int, where)
    if isinstance(default, float):
        return _coerce(text, float, where)
    if isinstance(default, (dict, list, tuple)) or (hasattr(default, "get_dict")):
        try:
            return json.loads(text)
        except json.JSONDecodeError:
            raise ConfigError(f"{where}={value!r}: expected JSON (MetaDrive's default is {default!r})") from None
    if default is None:  # untyped default: JSON if it parses (numbers, true/false, null, dicts), else the string
        try:
            return json.loads(text)
        except json.JSONDecodeError:
            return text
    return text


def check_metadrive_options(options: Mapping[str, Any], defaults: Optional[Mapping[str, Any]] = None) -> Dict[str, Any]:
    """Check ``env.metadrive`` against MetaDrive's own config keys and give each value the type
    of MetaDrive's default (``"0.5"`` -> 0.5). Unknown or package-managed keys are a ConfigError."""
    import difflib

    from dreamer_sac.config import ConfigError

    if not options:
        return {}
    defaults = metadrive_default_config() if defaults is None else defaults
    known = sorted(k for k in defaults.keys() if not str(k).startswith("_"))
    out: Dict[str, Any] = {}
    for key, value in options.items():
        where = f"env.metadrive.{key}"
        if key in MANAGED_METADRIVE_KEYS:
            raise ConfigError(f"{where}: set by this package; use {MANAGED_METADRIVE_KEYS[key]} instead")
        if key not in defaults:
            close = difflib.get_close_matches(str(key), known, n=3)
            hint = f"; did you mean {', '.join(close)}?" if close else ""
            raise ConfigError(f"{where}: not a MetaDrive 0.4.3 config key{hint} "
                              f"(MetaDriveEnv.default_config() lists {len(known)} keys)")
        out[key] = _coerce_like(value, defaults[key], where)
    return out


ENV_KINDS = EnvKinds()  # the registered environment kinds, live (dreamer_sac/envs/kinds.py)


@dataclass
class EnvConfig:
    """The driving task. Defaults are the paper's Sec. 4.1 values."""

    kind: str = field(default="metadrive", metadata={
        "help": "Which environment: the paper's MetaDrive task, or 'fake', a simulator-free straight-road task with the "
                "same observation/reward/termination contract for tests and learning regression checks (envs/fake.py).",
        "choices": ENV_KINDS})
    map: str = field(default="CC", metadata={"help": "MetaDrive block sequence of the train/test road (BIG_BLOCK_SEQUENCE)."})
    long_map: str = field(
        default="CCCCCCCC",
        metadata={"help": "Block sequence of the `long` scenario set (~3x the CC route; see docs/environment.md)."},
    )
    traffic_density: float = field(default=0.1, metadata={"range": "[0, 1]", "help": "MetaDrive traffic density (vehicles per lane-metre scale)."})
    horizon: int = field(default=300, metadata={"range": ">= 1", "help": "Decisions per episode before truncation (a time limit, not a termination)."})
    decision_repeat: int = field(default=20, metadata={"range": ">= 1", "help": "Physics frames per decision (0.02 s each)."})
    image_source: str = field(
        default="topdown",
        metadata={"help": "Image modality: ego-centred top-down semantic view (CPU, offline) or front RGB camera (assets+GPU).",
                  "choices": ["topdown", "rgb"]},
    )
    image_size: int = field(default=84, metadata={"range": ">= 16", "help": "Square image side in pixels."})
    topdown_range: float = field(default=30.0, metadata={"range": "> 0", "help": "Half-width in metres of the top-down view (view is 2x this wide)."})
    lidar_rays: int = field(default=120, metadata={"range": ">= 1", "help": "Number of LiDAR rays in the vector observation."})
    lidar_range: float = field(default=50.0, metadata={"range": "> 0", "help": "LiDAR range in metres; ray value = distance / range."})
    yaw_rate_scale: float = field(default=1.0, metadata={"range": "> 0", "help": "Yaw rate (rad/s) that maps to 1.0 in the vector (clipped to [-1, 1])."})
    beta_d: float = field(default=1.0, metadata={"help": "R_eff weight of longitudinal progress (paper Eq. 3)."})
    beta_s: float = field(default=0.1, metadata={"help": "R_eff weight of speed / v_max (paper Eq. 3)."})
    beta_c: float = field(default=1.0, metadata={"help": "R_lane weight of |lateral offset| / lane width (paper Eq. 4)."})
    success_reward: float = field(default=10.0, metadata={"help": "r_success, added on arrival (paper Eq. 5)."})
    crash_penalty: float = field(default=40.0, metadata={"help": "p_crash, subtracted on a collision (paper Eq. 5)."})
    out_of_road_penalty: float = field(default=40.0, metadata={"help": "p_out, subtracted when leaving the road (paper Eq. 5)."})
    random_start: float = field(default=0.0, metadata={
        "range": "[0, 1]",
        "help": "Fraction of the training set's resets that start at a uniformly random point of the route instead of its "
                "beginning (the rest of the route, up to the same destination); validation, test and long sets always "
                "start at the beginning. 0 = the paper (every episode from the start)."})
    metadrive: Dict[str, Any] = field(
        default_factory=dict,
        metadata={"help": "Further MetaDrive options passed through to its config, e.g. "
                          "--set env.metadrive.accident_prob=0.5 (checked against MetaDriveEnv.default_config())."})

    @property
    def reward_parts(self):
        """The reward parts the environment of ``kind`` declares (:class:`~dreamer_sac.data.RewardPart`)."""
        return declared_reward_parts(self.kind)

    CONFIG_BLOCK = "env"  # the name check_fields gives the fields in its messages

    def validate(self) -> None:
        from dreamer_sac.config import ConfigError, check_fields

        check_fields(self)  # choices (env.kind: the registered kinds) and ranges of the fields' metadata
        for name in ("map", "long_map"):
            check_block_sequence(getattr(self, name), f"env.{name}")
        if isinstance(self.metadrive, str):  # a whole dict given as JSON on the command line
            try:
                self.metadrive = json.loads(self.metadrive)
            except json.JSONDecodeError:
                raise ConfigError(f"env.metadrive={self.metadrive!r}: expected a JSON object, or set one key "
                                  f"with env.metadrive.KEY=VALUE") from None
        if not isinstance(self.metadrive, Mapping) or not all(isinstance(k, str) for k in self.metadrive):
            raise ConfigError(f"env.metadrive={self.metadrive!r}: expected a mapping of MetaDrive option names to values")
        for key in self.metadrive:
            if key in MANAGED_METADRIVE_KEYS:
                raise ConfigError(f"env.metadrive.{key}: set by this package; use {MANAGED_METADRIVE_KEYS[key]} instead")

    @property
    def image_channels(self) -> int:
        """Top-down: road, past positions, traffic at t, t-5, t-10 (5); RGB: 3."""
        return 5 if self.image_source == "topdown" else 3

    @property
    def image_shape(self) -> Tuple[int, int, int]:
        return (self.image_channels, self.image_size, self.image_size)

    @property
    def vector_dim(self) -> int:
        return self.lidar_rays + 5

    @property
    def action_dim(self) -> int:
        return 2
