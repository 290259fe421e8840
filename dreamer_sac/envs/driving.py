"""The paper's driving task (Sec. 4.1) as a gymnasium environment on MetaDrive 0.4.3.

Observation ``{"image": uint8 (C, 84, 84), "vector": float32 (125,)}``; action ``[steer, throttle]``
in [-1, 1]^2; reward R = R_eff + R_lane + R_term (Eqs. 3-6) with the parts in ``info``.
``terminated`` only for collision, out-of-road or arrival; the horizon gives ``truncated``.

MetaDrive allows one engine per process: create at most one of these per process (use
:mod:`dreamer_sac.envs.workers` for parallel environments and evaluation beside training).
"""

from __future__ import annotations

import math
import os
from dataclasses import asdict
from typing import Any, Dict, Optional, Tuple

import gymnasium as gym
import numpy as np

from dreamer_sac.envs.config import SCENARIO_SETS, EnvConfig, ScenarioSet, as_scenario_set, check_metadrive_options
from dreamer_sac.envs.rewards import DEFAULT_REWARD_PARTS, RewardParts, efficiency_reward, lane_reward, terminal_reward
from dreamer_sac.envs.runtime import quiet_simulator

quiet_simulator()  # before MetaDrive / pygame are imported (lazily, below)

SECONDS_PER_PHYSICS_STEP = 0.02


class EnvironmentError_(RuntimeError):
    """The simulator could not be created or stepped; the message says why."""


class RGBAssetsMissingError(EnvironmentError_):
    pass


def _disable_asset_download() -> None:
    """Physics-only and top-down use needs no asset file; never try to download (no internet here,
    and we must not write into site-packages). Patched in this process only."""
    from metadrive.engine.base_engine import BaseEngine

    BaseEngine.try_pull_asset = staticmethod(lambda: None)


def metadrive_assets_present() -> bool:
    from metadrive.engine.asset_loader import AssetLoader

    path = str(AssetLoader.asset_path)
    return os.path.isdir(os.path.join(path, "models")) and os.path.isdir(os.path.join(path, "textures"))


def lane_follow_action(env, speed_kmh: float = 30.0) -> np.ndarray:
    """A scripted pure-pursuit lane follower (no obstacle avoidance), for smoke runs and demos."""
    vehicle = env.vehicle
    lane = vehicle.lane
    s, lateral = lane.local_coordinates(vehicle.position)
    target_heading = lane.heading_theta_at(s + 8.0)
    error = (target_heading - vehicle.heading_theta + np.pi) % (2 * np.pi) - np.pi
    steer = float(np.clip(1.5 * error - 0.15 * lateral, -1.0, 1.0))
    throttle = float(np.clip(0.1 * (speed_kmh - vehicle.speed_km_h), -1.0, 1.0))
    return np.array([steer, throttle], dtype=np.float32)


def _signed_angle(a: float, b: float) -> float:
    """a - b wrapped to (-pi, pi]."""
    d = (a - b + math.pi) % (2.0 * math.pi) - math.pi
    return d


STOCK_CHECKPOINT_RANGE_M = 5.0  # MetaDrive's BaseNavigation.CKPT_UPDATE_RANGE


def checkpoint_update_range(max_speed_km_h: float, decision_repeat: int) -> float:
    """How far into the next road of the route (m) the navigation may first see the car and still
    advance to it: MetaDrive's 5 m plus the distance one decision covers at top speed.

    MetaDrive 0.4.3 localises the car once per decision (``BaseVehicle.after_step``) and moves its
    reference road on only if the car is then within ``CKPT_UPDATE_RANGE`` = 5 m of the next road's
    start. One decision of 20 frames at 80 km/h covers 8.9 m, so above 45 km/h the car can skip the
    window; the reference road then stays behind for the rest of the episode (route completion
    stalls, progress and the lateral offset are measured on a lane the car has left). Measured: test
    scenario 17, a time-out after r_lane = -7871 (docs/environment.md, "Navigation at speed").
    """
    return STOCK_CHECKPOINT_RANGE_M + max_speed_km_h / 3.6 * decision_repeat * SECONDS_PER_PHYSICS_STEP


def _navigation_class(update_range_m: float):
    """MetaDrive's route navigation with the checkpoint window widened to ``update_range_m``."""
    from metadrive.component.navigation_module.node_network_navigation import NodeNetworkNavigation

    return type("RouteNavigation", (NodeNetworkNavigation,), {"CKPT_UPDATE_RANGE": float(update_range_m)})


def _build_metadrive_class():
    """Defined lazily so importing this module does not import MetaDrive (and Panda3D)."""
    from metadrive.envs.metadrive_env import MetaDriveEnv
    from metadrive.obs.observation_base import BaseObservation

    class DrivingObservation(BaseObservation):
        """LiDAR (120 rays / 50 m) + 5 ego values, plus the image modality."""

        def __init__(self, config, cfg: EnvConfig):
            super().__init__(config)
            self.cfg = cfg
            self._last_heading = 0.0
            if self.cfg.image_source == "topdown":
                from dreamer_sac.envs.topdown import HeadingUpTopDown

                self.image_obs = HeadingUpTopDown(config["vehicle_config"], self.cfg.image_size, self.cfg.topdown_range)
            else:
                from metadrive.obs.image_obs import ImageObservation

                self.image_obs = ImageObservation(config, "rgb_camera", clip_rgb=False)

        @property
        def observation_space(self):
            c = self.cfg
            return gym.spaces.Dict({
                "image": gym.spaces.Box(0, 255, c.image_shape, dtype=np.uint8),
                "vector": gym.spaces.Box(-1.0, 1.0, (c.vector_dim,), dtype=np.float32),
            })

        def reset(self, env, vehicle=None):
            self.image_obs.reset(env, vehicle)
            self._last_heading = vehicle.heading_theta if vehicle is not None else 0.0

        def ego_values(self, vehicle) -> np.ndarray:
            """The paper's 5 ego values, built from the vehicle because the stock entries are off
            (steering squeezed into 0.49-0.51, unsigned saturating yaw rate; see metadrive.md)."""
            dt = self.config["decision_repeat"] * SECONDS_PER_PHYSICS_STEP
            yaw_rate = _signed_angle(vehicle.heading_theta, self._last_heading) / dt
            self._last_heading = vehicle.heading_theta
            prev_steer, prev_throttle = vehicle.last_current_action[-1]
            return np.array([
                np.clip(vehicle.speed_km_h / vehicle.max_speed_km_h, -1.0, 1.0),
                np.clip(vehicle.steering, -1.0, 1.0),
                np.clip(prev_steer, -1.0, 1.0),
                np.clip(prev_throttle, -1.0, 1.0),
                np.clip(yaw_rate / self.cfg.yaw_rate_scale, -1.0, 1.0),
            ], dtype=np.float32)

        def lidar(self, vehicle) -> np.ndarray:
            lidar_cfg = vehicle.config["lidar"]
            cloud, _ = self.engine.get_sensor("lidar").perceive(
                vehicle, physics_world=self.engine.physics_world.dynamic_world,
                num_lasers=lidar_cfg["num_lasers"], distance=lidar_cfg["distance"], show=False)
            return np.clip(np.asarray(cloud, dtype=np.float32), 0.0, 1.0)

        def observe(self, vehicle):
            vector = np.concatenate([self.lidar(vehicle), self.ego_values(vehicle)]).astype(np.float32)
            if self.cfg.image_source == "topdown":
                image = self.image_obs.observe(vehicle)
            else:
                frame = self.image_obs.observe()  # (H, W, 3, stack) uint8
                image = np.ascontiguousarray(np.transpose(frame[..., -1], (2, 0, 1))).astype(np.uint8)
            return {"image": image, "vector": vector}

        def destroy(self):
            self.image_obs.destroy()
            super().destroy()

    class DreamerSACMetaDrive(MetaDriveEnv):
        def __init__(self, md_config: dict, cfg: EnvConfig):
            self.dsac_cfg = cfg  # needed by get_single_observation, which MetaDrive calls during __init__
            super().__init__(md_config)

        def get_single_observation(self, _=None):
            return DrivingObservation(self.config, self.dsac_cfg)

        def reward_function(self, vehicle_id: str):
            """R_eff, R_lane, R_term of the paper (Eqs. 3-5), added together (Eq. 6)."""
            cfg = self.dsac_cfg
            vehicle = self.agents[vehicle_id]
            nav = vehicle.navigation
            # progress along the route (MetaDrive's choice of lane); the lateral offset y_t of Eq. 4
            # from the centre of the lane the car is in (the same lane whenever it is on the route)
            if vehicle.lane in nav.current_ref_lanes:
                lane, forward = vehicle.lane, True
            else:
                lane = nav.current_ref_lanes[0]
                forward = not nav.current_road.is_negative_road()
            long_last, _ = lane.local_coordinates(vehicle.last_position)
            long_now, lateral_now = lane.local_coordinates(vehicle.position)
            if lane is not vehicle.lane:
                _, lateral_now = vehicle.lane.local_coordinates(vehicle.position)
            flags = self.termination_flags(vehicle)
            parts = RewardParts(
                r_eff=efficiency_reward(long_now - long_last, vehicle.speed_km_h, vehicle.max_speed_km_h, forward,
                                        cfg.beta_d, cfg.beta_s),
                r_lane=lane_reward(lateral_now, vehicle.lane.width, cfg.beta_c),
                r_term=terminal_reward(flags["arrive_dest"], flags["crash"], flags["out_of_road"],
                                       cfg.success_reward, cfg.crash_penalty, cfg.out_of_road_penalty),
            )
            info = dict(r_eff=parts.r_eff, r_lane=parts.r_lane, r_term=parts.r_term,
                        route_completion=float(nav.route_completion), **flags)
            return parts.total, info

        def termination_flags(self, vehicle) -> Dict[str, bool]:
            crashed = bool(vehicle.crash_vehicle or vehicle.crash_object or vehicle.crash_building or vehicle.crash_human)
            return {
                "arrive_dest": bool(self._is_arrive_destination(vehicle)),
                "out_of_road": bool(self._is_out_of_road(vehicle)),
                "crash": crashed,
            }

    return DreamerSACMetaDrive


_METADRIVE_CLASS = None


class MetaDriveCCEnv(gym.Env):
    """Gymnasium environment of the paper's task on one scenario set (`train`, `test`, `long`, or
    any :class:`~dreamer_sac.envs.config.ScenarioSet`: a range of map seeds on a block sequence).

    ``reset(seed=s)`` seeds the environment's generator, which picks the scenario uniformly from
    the set; ``reset(options={"scenario": i})`` picks scenario ``i`` of the set (0-based) directly.
    Resets are deterministic: the same scenario and the same actions give identical observations.
    ``config.metadrive`` holds further MetaDrive options, checked against MetaDrive's own keys.
    """

    metadata = {"render_modes": ["rgb_array"]}
    # the reward parts every step's info carries (r_eff, r_lane: MSE heads; r_term: two-hot head);
    # the replay columns, the world model's reward heads and the evaluation sums follow this
    reward_parts = DEFAULT_REWARD_PARTS

    def __init__(self, config: Optional[EnvConfig] = None, scenarios: "str | ScenarioSet" = "train", **overrides: Any):
        global _METADRIVE_CLASS
        cfg = config or EnvConfig()
        if overrides:
            cfg = EnvConfig(**{**asdict(cfg), **overrides})
        cfg.validate()
        scenario_set = as_scenario_set(scenarios)
        self.cfg = cfg
        self.scenarios = scenario_set
        self.scenario_set = scenario_set.name
        self.start_seed, self.num_scenarios = scenario_set.start_seed, scenario_set.num_scenarios
        if cfg.image_source == "rgb" and not metadrive_assets_present():
            raise RGBAssetsMissingError(
                "env.image_source='rgb' needs MetaDrive's 3D assets, which are not installed. Get them with "
                "`python -m metadrive.pull_asset` (needs internet), and run on a machine with a GPU/OpenGL; "
                "or use env.image_source='topdown', which works offline on CPU.")
        extra = check_metadrive_options(cfg.metadrive)
        _disable_asset_download()
        if _METADRIVE_CLASS is None:
            _METADRIVE_CLASS = _build_metadrive_class()
        vehicle_config = dict(lidar=dict(num_lasers=cfg.lidar_rays, distance=cfg.lidar_range, num_others=0))
        if isinstance(extra.get("vehicle_config"), dict):  # merged, so the LiDAR stays the task's
            vehicle_config = {**extra.pop("vehicle_config"), **vehicle_config}
        if "navigation_module" not in vehicle_config:
            update_range = checkpoint_update_range(float(vehicle_config.get("max_speed_km_h", 80.0)),
                                                   cfg.decision_repeat)
            vehicle_config["navigation_module"] = _navigation_class(update_range)
        md_config = dict(
            map=scenario_set.road(cfg),
            traffic_density=cfg.traffic_density,
            horizon=cfg.horizon,
            decision_repeat=cfg.decision_repeat,
            start_seed=self.start_seed,
            num_scenarios=self.num_scenarios,
            use_render=False,
            log_level=50,
            force_destroy=True,  # bit-identical repeated resets (metadrive.md, "Engine rules")
            vehicle_config=vehicle_config,
        )
        md_config.update(extra)
        if cfg.image_source == "rgb":
            from metadrive.component.sensors.rgb_camera import RGBCamera

            md_config.update(image_observation=True, norm_pixel=False, stack_size=1,
                             sensors={"rgb_camera": (RGBCamera, cfg.image_size, cfg.image_size)})
        try:
            self._env = _METADRIVE_CLASS(md_config, cfg)
        except Exception as exc:  # MetaDrive raises bare assertions on bad configs
            raise EnvironmentError_(f"MetaDrive could not be created with {md_config['map']!r}: {exc!r}") from exc
        self.observation_space = gym.spaces.Dict({
            "image": gym.spaces.Box(0, 255, cfg.image_shape, dtype=np.uint8),
            "vector": gym.spaces.Box(-1.0, 1.0, (cfg.vector_dim,), dtype=np.float32),
        })
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)
        self.scenario: Optional[int] = None
        self._start_m = 0.0
        self._distance = 0.0
        self._last_position = np.zeros(2)

    # ------------------------------------------------------------------ gymnasium API
    def reset(self, *, seed: Optional[int] = None, options: Optional[dict] = None):
        super().reset(seed=seed)
        index = self.scenario = self.scenarios.pick(self.np_random, options)
        start = self.scenarios.start(self.np_random, self.cfg.random_start, options)
        obs, _ = self._env.reset(seed=self.start_seed + index)
        self._start_m = 0.0
        if start is not None:
            obs = self._start_along_route(start)
        vehicle = self._env.agent
        self._distance = 0.0
        self._last_position = np.asarray(vehicle.position, dtype=np.float64)
        info = {"scenario": index, "map_seed": self.start_seed + index,
                "route_length": float(vehicle.navigation.total_length), "start_m": self._start_m}
        return obs, info

    # a random start (env.random_start) lies on the route between its beginning and this many metres
    # before its end, and at least START_CLEARANCE_M (centre to centre) from every other vehicle
    START_END_MARGIN_M = 20.0
    START_CLEARANCE_M = 10.0
    START_TRIES = 4

    def _route_roads(self):
        """The roads of the current route in order: (start node, end node, length of the shortest
        lane) each, from the navigation's checkpoints."""
        graph = self._env.current_map.road_network.graph
        nodes = self._env.agent.navigation.checkpoints
        return [(a, b, min(float(lane.length) for lane in graph[a][b])) for a, b in zip(nodes[:-1], nodes[1:])]

    def _start_along_route(self, fraction: float):
        """Reset the same scenario again with the car spawned ``fraction`` of the way along the
        startable route (its first ``length - START_END_MARGIN_M`` metres); the destination is the
        route's own. MetaDrive spawns from ``agent_configs.default_agent`` (spawn road, longitude;
        it picks the lane itself), so that is set for this reset and restored. If the spot is
        within START_CLEARANCE_M of traffic (MetaDrive places cars in clusters), the next try draws a
        new fraction from the env's generator (uniform again); after START_TRIES the episode starts
        at the beginning. Sets ``self._start_m`` (metres of the route before the start point, 0 for
        the beginning) and returns the observation."""
        roads = self._route_roads()
        seed = self.start_seed + self.scenario
        startable = max(sum(r[2] for r in roads) - self.START_END_MARGIN_M, 0.0)
        agent_cfg = self._env.config["agent_configs"]["default_agent"]
        saved = (agent_cfg["spawn_lane_index"], agent_cfg["spawn_longitude"])
        try:
            for attempt in range(self.START_TRIES if roads else 0):  # no road to walk along: the plain start
                if attempt:
                    fraction = float(self.np_random.random())
                target = fraction * startable
                before = 0.0
                for a, b, length in roads:
                    if target < before + length or (a, b) == roads[-1][:2]:
                        break
                    before += length
                longitude = float(np.clip(target - before, 1.0, max(length - 1.0, 1.0)))
                agent_cfg["spawn_lane_index"] = (a, b, 0)  # MetaDrive draws the lane (random_spawn_lane_index)
                agent_cfg["spawn_longitude"] = longitude
                obs, _ = self._env.reset(seed=seed)
                if all(o["distance_m"] >= self.START_CLEARANCE_M for o in self.traffic()):
                    self._start_m = before + longitude
                    return obs
        finally:
            agent_cfg["spawn_lane_index"], agent_cfg["spawn_longitude"] = saved
        return self._env.reset(seed=seed)[0]  # self._start_m stays 0 (set by reset)

    def step(self, action):
        action = np.clip(np.asarray(action, dtype=np.float32).reshape(2), -1.0, 1.0)
        obs, reward, terminated, truncated, md_info = self._env.step(action)
        vehicle = self._env.agent
        position = np.asarray(vehicle.position, dtype=np.float64)
        self._distance += float(np.linalg.norm(position - self._last_position))
        self._last_position = position
        terminated = bool(terminated)
        truncated = bool(truncated) and not terminated
        info = {
            "r_eff": float(md_info["r_eff"]), "r_lane": float(md_info["r_lane"]), "r_term": float(md_info["r_term"]),
            "crash": bool(md_info["crash"]), "out_of_road": bool(md_info["out_of_road"]),
            "crash_vehicle": bool(vehicle.crash_vehicle),  # which kind of crash (crash = any of them)
            "crash_object": bool(vehicle.crash_object or vehicle.crash_building or vehicle.crash_human),
            "arrive_dest": bool(md_info["arrive_dest"]),
            "route_completion": float(md_info["route_completion"]),
            "distance": self._distance,  # metres driven since reset
            "start_m": self._start_m,  # metres of the route before where this episode started (env.random_start)
            "speed_kmh": float(vehicle.speed_km_h),
            "scenario": self.scenario,
            "map_seed": self.start_seed + self.scenario,
            "terminated": terminated, "truncated": truncated,
        }
        return obs, float(reward), terminated, truncated, info

    def close(self):
        if getattr(self, "_env", None) is not None:
            self._env.close()
            self._env = None

    # ------------------------------------------------------------------ helpers
    def scripted_action(self, speed_kmh: float) -> np.ndarray:
        """The scripted prefill policy (``train.prefill_policy=scripted``): a pure-pursuit lane
        follower at ``speed_kmh`` without obstacle avoidance (:func:`lane_follow_action`)."""
        return lane_follow_action(self, speed_kmh)

    def traffic(self) -> list:
        """Every other vehicle in the ego's frame (for analysis): dicts with ``lon_m`` (ahead > 0),
        ``lat_m`` (left > 0), ``distance_m`` (centre to centre) and ``speed_kmh``."""
        v = self.vehicle
        fwd = np.array([math.cos(v.heading_theta), math.sin(v.heading_theta)])
        left = np.array([-fwd[1], fwd[0]])
        out = []
        for o in self._env.engine.traffic_manager.vehicles:
            if o is v:
                continue
            d = np.asarray(o.position) - np.asarray(v.position)
            out.append({"lon_m": float(d @ fwd), "lat_m": float(d @ left), "distance_m": float(np.hypot(*d)),
                        "speed_kmh": float(o.speed_km_h)})
        return out

    @property
    def vehicle(self):
        return self._env.agent

    @property
    def metadrive(self):
        """The wrapped MetaDrive environment (for tests and analysis)."""
        return self._env

    def describe(self) -> Dict[str, Any]:
        return {"scenario_set": self.scenario_set, "seeds": [self.start_seed, self.start_seed + self.num_scenarios - 1],
                **asdict(self.cfg), "map": self._env.config["map"]}


def make_env(config: Optional[EnvConfig] = None, scenarios: "str | ScenarioSet" = "train") -> MetaDriveCCEnv:
    return MetaDriveCCEnv(config, scenarios=scenarios)
