"""Evaluation with the deterministic policy, and the paper's driving metrics (Table 2).

Collision and out-of-road frequency are events per kilometre of TOTAL distance driven over all
episodes, ``N / D_total`` (paper Sec. 4.2.1); average speed is total distance over total driving
time; average and maximum travel distance are over episodes.
"""

from __future__ import annotations

import hashlib
import json
import re
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence

import numpy as np

from dreamer_sac.config import ConfigError, parse_set_args, set_path
from dreamer_sac.data import DEFAULT_REWARD_NAMES, reward_names
from dreamer_sac.envs.config import EnvConfig, ScenarioSet, check_block_sequence, check_metadrive_options, parse_seed_range

SECONDS_PER_DECISION = 0.4  # decision_repeat 20 x 0.02 s (metadrive.md)


class EpisodeStats:
    """Accumulates one episode from (reward, info) of each step."""

    def __init__(self, reward_parts: Sequence[str] = DEFAULT_REWARD_NAMES):
        self.ret = 0.0
        self.length = 0
        self.parts = {k: 0.0 for k in reward_parts}  # per-part sums of the episode
        self.info: Dict = {}

    def add(self, reward: float, info: Dict) -> None:
        self.ret += float(reward)
        self.length += 1
        for k in self.parts:
            self.parts[k] += float(info.get(k, 0.0))
        self.info = info

    def summary(self, seconds_per_step: float = SECONDS_PER_DECISION) -> Dict[str, float]:
        info = self.info
        distance = float(info.get("distance", 0.0))
        arrived = bool(info.get("arrive_dest", False))
        return {
            "return": self.ret,
            "length": float(self.length),
            **{k: v for k, v in self.parts.items()},
            "crash": float(bool(info.get("crash", False))),
            # MetaDrive's arrival band reaches 5 m past the end of the final lane, where its
            # out-of-road test is true as well; R_term (Eq. 5) and end_state give the arrival
            # precedence, so such an episode is an arrival and no out-of-road event (Table 2's
            # out-of-road per km). A collision on the arrival step still counts as one.
            "out_of_road": float(bool(info.get("out_of_road", False)) and not arrived),
            "success": float(arrived),
            "distance_m": distance,
            "avg_speed_kmh": 3.6 * distance / max(self.length * seconds_per_step, 1e-9),
            "route_completion": float(info.get("route_completion", 0.0)),
            "scenario": float(info.get("scenario", -1) if info.get("scenario") is not None else -1),
        }

    def end_state(self) -> Dict[str, object]:
        """How the episode ended (from its last step's info): ``end`` is one of END_STATES, plus the
        last speed and the map seed. Not numeric, so kept out of :meth:`summary` (which is logged)."""
        info = self.info
        return {"end": end_state(info), "last_speed_kmh": float(info.get("speed_kmh", float("nan"))),
                "map_seed": int(info["map_seed"]) if info.get("map_seed") is not None else None}


# How an episode ended, in this order of precedence when several flags are set at once.
END_STATES = ("arrival", "crash_vehicle", "crash_object", "out_of_road", "time_out", "other")


def end_state(info: Dict) -> str:
    """``arrival`` / ``crash_vehicle`` (with traffic) / ``crash_object`` (any other collision) /
    ``out_of_road`` / ``time_out`` (the horizon) / ``other``, from the final step's info."""
    if info.get("arrive_dest"):
        return "arrival"
    if info.get("crash"):
        return "crash_vehicle" if info.get("crash_vehicle", True) else "crash_object"
    if info.get("out_of_road"):
        return "out_of_road"
    if info.get("truncated", True):
        return "time_out"
    return "other"


def summarize_episodes(episodes: Sequence[Dict[str, float]], seconds_per_step: float = SECONDS_PER_DECISION) -> Dict[str, float]:
    """Aggregate episode summaries into the paper's metrics (return, success, Table 2)."""
    if not episodes:
        raise ValueError("summarize_episodes needs at least one episode")
    ret = np.array([e["return"] for e in episodes], dtype=np.float64)
    dist = np.array([e["distance_m"] for e in episodes], dtype=np.float64)
    length = np.array([e["length"] for e in episodes], dtype=np.float64)
    crashes = float(sum(e["crash"] for e in episodes))
    outs = float(sum(e["out_of_road"] for e in episodes))
    total_km = dist.sum() / 1000.0
    total_hours = length.sum() * seconds_per_step / 3600.0
    nan = float("nan")
    return {
        "episodes": float(len(episodes)),
        "return_mean": float(ret.mean()),
        "return_std": float(ret.std()),
        "success_rate": float(np.mean([e["success"] for e in episodes])),
        "crash_rate": crashes / len(episodes),
        "out_of_road_rate": outs / len(episodes),
        "collision_per_km": crashes / total_km if total_km > 0 else nan,
        "out_of_road_per_km": outs / total_km if total_km > 0 else nan,
        "avg_speed_kmh": total_km / total_hours if total_hours > 0 else nan,
        "avg_distance_m": float(dist.mean()),
        "max_distance_m": float(dist.max()),
        "total_distance_km": float(total_km),
        "length_mean": float(length.mean()),
        "route_completion_mean": float(np.mean([e["route_completion"] for e in episodes])),
        **end_state_rates(episodes),
    }


def end_state_rates(episodes: Sequence[Dict]) -> Dict[str, float]:
    """``end_<state>``: the fraction of episodes that ended so (only for episodes carrying ``end``)."""
    ends = [e["end"] for e in episodes if isinstance(e.get("end"), str)]
    if not ends:
        return {}
    return {f"end_{k}": ends.count(k) / len(ends) for k in END_STATES}


def topdown_to_rgb(image: np.ndarray) -> np.ndarray:
    """(C, H, W) uint8 observation -> (H, W, 3) uint8 frame for videos: road grey, trail white,
    traffic blue (newest brightest); an RGB observation is just transposed."""
    if image.shape[0] == 3:
        return np.ascontiguousarray(np.transpose(image, (1, 2, 0)))
    road, trail = image[0].astype(np.float32), image[1].astype(np.float32)
    traffic = np.max(image[2:].astype(np.float32) * np.array([1.0, 0.6, 0.3])[: image.shape[0] - 2, None, None], axis=0)
    rgb = np.stack([0.55 * road + trail, 0.55 * road + trail, 0.55 * road + traffic + trail], axis=-1)
    h, w = rgb.shape[:2]
    rgb[h // 2 - 1: h // 2 + 2, w // 2 - 1: w // 2 + 2] = (40, 230, 40)  # the ego
    return np.clip(rgb, 0, 255).astype(np.uint8)


def write_video(frames: List[np.ndarray], path: Path, fps: int = 10, scale: int = 3) -> Path:
    import imageio.v2 as imageio

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    big = frames if scale == 1 else [np.kron(f, np.ones((scale, scale, 1), dtype=np.uint8)) for f in frames]
    tmp = path.with_name(path.name + ".tmp" + path.suffix)
    imageio.mimsave(tmp, big, duration=1.0 / fps, loop=0)
    tmp.replace(path)
    return path


@dataclass
class _Drive:
    """One evaluation episode in progress on one env: its index, the policy's recurrent state."""

    index: int
    obs: Dict[str, np.ndarray]
    state: Any
    prev: np.ndarray
    stats: EpisodeStats
    frames: Optional[List[np.ndarray]]
    first: bool = True


def evaluate_policy(agent, env, episodes: int, num_scenarios: int, scenario_offset: int = 0,
                    video_path: Optional[Path] = None,
                    reward_parts: Sequence = DEFAULT_REWARD_NAMES, explore: bool = False) -> List[Dict[str, float]]:
    """Run ``episodes`` episodes with the deterministic policy (``explore=True``: the exploring,
    sampled one, for analysis); episode i uses scenario ``(offset + i) mod num_scenarios`` of the
    env's set, so results are reproducible. Each episode sums every reward part the environment
    declares (``reward_parts``); results are in episode order.

    ``env`` may be a list of envs (simulator workers): episodes go to the next free one and the
    policy acts for each at batch 1, so every episode computes exactly what it computes alone
    (the deterministic policy's results equal one worker's). It acts for whichever simulator
    answers first, while the others step or reset side by side. With ``explore`` the sampled
    noise is drawn in another order than with one worker."""
    import torch

    from dreamer_sac.envs.workers import LocalEnv

    envs = [e if hasattr(e, "reset_async") else LocalEnv(lambda e=e: e)
            for e in (env if isinstance(env, (list, tuple)) else [env])]
    drives = _Drives(agent, envs, episodes, num_scenarios, scenario_offset, video_path, reward_names(reward_parts),
                     explore)
    # with several simulators the policy acts on one core and leaves the other to them; acting at
    # batch 1 gives the same bits on 1 and on 2 threads (tests/test_evaluation.py)
    threads = torch.get_num_threads()
    if len(envs) > 1:
        torch.set_num_threads(1)
    try:
        return drives.run()
    finally:
        torch.set_num_threads(threads)


class _Drives:
    """The episodes of one evaluation over its envs: each env resets, then acts and steps to the
    episode's end, then takes the next episode; the loop serves whichever env answers first."""

    def __init__(self, agent, envs, episodes, num_scenarios, offset, video_path, names, explore):
        self.agent, self.envs, self.num_scenarios, self.offset = agent, envs, num_scenarios, offset
        self.video_path, self.names, self.explore = video_path, names, explore
        self.action_dim = envs[0].action_space.shape[0]
        self.results: List[Optional[Dict[str, Any]]] = [None] * episodes
        self.queue = iter(range(episodes))
        self.waiting: Dict[int, Any] = {}  # env -> the env, while its reset or step is under way
        self.resetting: Dict[int, int] = {}  # env -> the episode its reset starts
        self.driving: Dict[int, _Drive] = {}
        self.timeout = max(float(getattr(e, "timeout", 0.0) or 0.0) for e in envs) or None

    def run(self) -> List[Dict[str, Any]]:
        from dreamer_sac.envs.workers import first_ready

        for w in range(min(len(self.envs), len(self.results))):
            self._reset(w)
        while self.waiting:
            w = first_ready(self.waiting, self.timeout)
            del self.waiting[w]
            if w in self.resetting:
                i = self.resetting.pop(w)
                obs, _info = self.envs[w].reset_wait()
                frames = [topdown_to_rgb(obs["image"])] if (self.video_path is not None and i == 0) else None
                self.driving[w] = _Drive(i, obs, self.agent.initial_state(1), np.zeros((1, self.action_dim), np.float32),
                                         EpisodeStats(self.names), frames)
                self._act(w)
            else:
                self._stepped(w)
        return self.results  # type: ignore[return-value]

    def _reset(self, w: int) -> None:
        i = next(self.queue, None)
        if i is not None:
            self.envs[w].reset_async(options={"scenario": (self.offset + i) % self.num_scenarios})
            self.resetting[w], self.waiting[w] = i, self.envs[w]

    def _act(self, w: int) -> None:
        d = self.driving[w]
        action, d.state = self.agent.act({k: v[None] for k, v in d.obs.items()}, d.prev, np.array([d.first]), d.state,
                                         explore=self.explore)
        self.envs[w].step_async(action[0])
        d.prev, d.first = action.astype(np.float32), False
        self.waiting[w] = self.envs[w]

    def _stepped(self, w: int) -> None:
        d = self.driving[w]
        d.obs, reward, terminated, truncated, info = self.envs[w].step_wait()
        d.stats.add(reward, info)
        if d.frames is not None:
            d.frames.append(topdown_to_rgb(d.obs["image"]))
        if not (terminated or truncated):
            self._act(w)
            return
        self.results[d.index] = {**d.stats.summary(), **d.stats.end_state()}
        if d.frames is not None:
            write_video(d.frames, self.video_path)
        del self.driving[w]
        self._reset(w)


def markdown_table(summary: Dict[str, float], title: str) -> str:
    rows = [
        ("Episodes", f"{summary['episodes']:.0f}"),
        ("Return (mean ± std)", f"{summary['return_mean']:.1f} ± {summary['return_std']:.1f}"),
        ("Success rate", f"{100 * summary['success_rate']:.0f}%"),
        ("Collision (/km)", f"{summary['collision_per_km']:.2f}"),
        ("Out-of-road (/km)", f"{summary['out_of_road_per_km']:.2f}"),
        ("Avg speed (km/h)", f"{summary['avg_speed_kmh']:.1f}"),
        ("Avg distance (m)", f"{summary['avg_distance_m']:.1f}"),
        ("Max distance (m)", f"{summary['max_distance_m']:.1f}"),
        ("Route completion", f"{100 * summary['route_completion_mean']:.0f}%"),
    ]
    if "end_time_out" in summary:
        n = summary["episodes"]
        rows.append(("End states", ", ".join(f"{k.replace('_', ' ')} {round(summary[f'end_{k}'] * n):.0f}"
                                             for k in END_STATES if summary.get(f"end_{k}", 0) > 0)))
    lines = [f"### {title}", "", "| Metric | Value |", "|---|---|"] + [f"| {k} | {v} |" for k, v in rows]
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------- what is evaluated
@dataclass
class EvalTask:
    """The evaluated task: a scenario set (map seeds + block sequence) and the env config, with
    the overrides that produced it. ``label`` names the output files (``eval_<label>.json``)."""

    scenarios: ScenarioSet
    env: EnvConfig
    label: str
    overrides: List[str] = field(default_factory=list)

    def describe(self) -> Dict[str, Any]:
        first, last = self.scenarios.seeds
        road = self.scenarios.road(self.env)
        env = asdict(self.env)
        env["map"] = road  # the road driven, whichever chose it (--map, env.map, or env.long_map for `long`)
        return {"label": self.label, "scenario_set": self.scenarios.name, "map": road,
                "seeds": [first, last], "num_scenarios": self.scenarios.num_scenarios,
                "traffic_density": self.env.traffic_density, "horizon": self.env.horizon,
                "metadrive": dict(self.env.metadrive), "overrides": list(self.overrides), "env": env}

    def markdown(self) -> str:
        d = self.describe()
        extra = f", MetaDrive options `{json.dumps(d['metadrive'])}`" if d["metadrive"] else ""
        given = f"; overrides: `{' '.join(self.overrides)}`" if self.overrides else ""
        return (f"Task: `{d['scenario_set']}` set, road `{d['map']}`, map seeds {d['seeds'][0]}-{d['seeds'][1]} "
                f"({d['num_scenarios']} scenarios), traffic density {d['traffic_density']}, horizon {d['horizon']}"
                f"{extra}{given}.\n")


_OBSERVATION_FIELDS = ("image_source", "image_size", "lidar_rays")


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9._=-]+", "_", text).strip("_")


def make_eval_task(env: EnvConfig, scenarios: str = "test", seeds: Optional[str] = None, map: Optional[str] = None,
                   traffic_density: Optional[float] = None, sets: Sequence[str] = (), name: Optional[str] = None) -> EvalTask:
    """Resolve and check what to evaluate, starting from a run's env config. Every bad value is a
    ConfigError here, before any simulator starts: an unknown set, a bad seed range, an unknown
    block letter, a non-``env.*`` key, an unknown MetaDrive option, or a change of the observation
    the agent was trained on."""
    base = ScenarioSet.named(scenarios)
    cfg = EnvConfig(**{**asdict(env), "metadrive": dict(env.metadrive)})
    given: List[str] = []  # the flags, as recorded
    parts: List[str] = [scenarios]  # the default label
    metadrive: Dict[str, Any] = {}
    for key, value in parse_set_args(sets).items():
        if not key.startswith("env."):
            raise ConfigError(f"--set {key}={value}: eval changes only the task; use an env.* key "
                              f"(e.g. env.traffic_density=0.3 or env.metadrive.accident_prob=0.5)")
        if key.startswith("env.metadrive."):
            metadrive[key[len("env.metadrive."):]] = value
        else:
            set_path(cfg, key[len("env."):], value)
        given.append(f"--set {key}={value}")
        parts.append(f"{key.rsplit('.', 1)[-1]}={value}")
    if seeds is not None:
        start, count = parse_seed_range(seeds)
        given.append(f"--seeds {seeds}")
        parts.insert(1, f"seeds{start}-{start + count - 1}")
    road = None
    if map is not None:
        check_block_sequence(map, "--map")
        road = map
        given.append(f"--map {map}")
        parts.append(f"map{map}")
    if traffic_density is not None:
        set_path(cfg, "traffic_density", traffic_density)
        given.append(f"--traffic-density {traffic_density}")
        parts.append(f"traffic{traffic_density:g}")
    if seeds is not None:
        task_set = ScenarioSet(base.name, start, count, road)
    else:
        task_set = ScenarioSet(base.name, base.start_seed, base.num_scenarios, road)
    try:
        cfg.validate()
    except ConfigError:
        raise
    except (TypeError, ValueError) as exc:
        raise ConfigError(str(exc)) from None
    if metadrive:
        cfg.metadrive = {**cfg.metadrive, **metadrive}
    cfg.metadrive = check_metadrive_options(cfg.metadrive) if cfg.metadrive else {}
    for f in _OBSERVATION_FIELDS:
        if getattr(cfg, f) != getattr(env, f):
            raise ConfigError(f"env.{f}={getattr(cfg, f)!r}: the agent was trained on env.{f}={getattr(env, f)!r}; "
                              f"an evaluation cannot change the observation")
    label = name or _slug("-".join(parts))
    if len(label) > 80:
        label = label[:60] + "-" + hashlib.sha1(label.encode()).hexdigest()[:8]
    if not re.fullmatch(r"[A-Za-z0-9._=-]+", label):
        raise ConfigError(f"--name {label!r}: use letters, digits and . _ = - only (it names eval_<name>.json)")
    return EvalTask(task_set, cfg, label, given)


def evaluate(agent, task: EvalTask, episodes: Optional[int] = None, video_path: Optional[Path] = None,
             timeout: float = 120.0, worker_name: str = "eval", explore: bool = False, workers: int = 1
             ) -> Dict[str, Any]:
    """Evaluate ``agent`` (deterministic policy; ``explore=True``: its exploring policy) on ``task``
    in ``workers`` simulator worker processes (no more than episodes; see :func:`evaluate_policy`).
    ``episodes`` defaults to one per scenario. Returns {"task", "summary", "episodes", "seconds", "workers"}."""
    from dreamer_sac.envs.workers import EnvFactory, EnvWorker

    n = task.scenarios.num_scenarios if episodes is None else int(episodes)
    if n < 1:
        raise ConfigError(f"--episodes {n}: must be at least 1")
    if workers < 1:
        raise ConfigError(f"--workers {workers}: must be at least 1")
    t0 = time.perf_counter()
    started: List[Any] = []
    try:
        for k in range(min(workers, n)):
            started.append(EnvWorker(EnvFactory(task.env, task.scenarios), timeout=timeout,
                                     name=worker_name if k == 0 else f"{worker_name}-{k}"))
        eps = evaluate_policy(agent, started, n, task.scenarios.num_scenarios, video_path=video_path,
                              reward_parts=task.env.reward_parts, explore=explore)
    finally:
        for worker in started:
            worker.close()
    return {"task": task.describe(), "summary": summarize_episodes(eps), "episodes": eps,
            "seconds": time.perf_counter() - t0, "workers": len(started)}
