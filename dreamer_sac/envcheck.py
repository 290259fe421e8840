"""``dreamer-sac env-check``: the task's configuration, spaces and measured speed."""

from __future__ import annotations

import json
import time
from dataclasses import asdict
from typing import Any, Dict

import numpy as np

from dreamer_sac.envs.config import SCENARIO_SETS, EnvConfig
from dreamer_sac.envs.driving import lane_follow_action


def measure(config: EnvConfig, scenarios: str = "train", steps: int = 300, policy: str = "lane") -> Dict[str, Any]:
    from dreamer_sac.envs.driving import MetaDriveCCEnv

    t0 = time.perf_counter()
    env = MetaDriveCCEnv(config, scenarios=scenarios)
    construct_s = time.perf_counter() - t0
    rng = np.random.default_rng(0)
    try:
        t0 = time.perf_counter()
        obs, info = env.reset(seed=0)
        first_reset_s = time.perf_counter() - t0
        step_time = 0.0
        reset_time = 0.0
        resets = 0
        episode_returns, ret = [], 0.0
        for _ in range(steps):
            action = lane_follow_action(env) if policy == "lane" else rng.uniform(-1, 1, 2).astype(np.float32)
            t0 = time.perf_counter()
            obs, reward, terminated, truncated, info = env.step(action)
            step_time += time.perf_counter() - t0
            ret += reward
            if terminated or truncated:
                episode_returns.append(ret)
                ret = 0.0
                t0 = time.perf_counter()
                env.reset()
                reset_time += time.perf_counter() - t0
                resets += 1
        spaces = {
            "observation": {k: {"shape": list(s.shape), "dtype": str(s.dtype), "low": float(np.min(s.low)),
                                "high": float(np.max(s.high))} for k, s in env.observation_space.spaces.items()},
            "action": {"shape": list(env.action_space.shape), "low": env.action_space.low.tolist(),
                       "high": env.action_space.high.tolist()},
        }
    finally:
        env.close()
    return {
        "config": asdict(config),
        "scenario_set": scenarios,
        "seeds": [SCENARIO_SETS[scenarios][0], sum(SCENARIO_SETS[scenarios]) - 1],
        "spaces": spaces,
        "policy": policy,
        "steps": steps,
        "construct_s": round(construct_s, 3),
        "first_reset_s": round(first_reset_s, 3),
        "env_step_per_s": round(steps / step_time, 1),
        "with_resets_per_s": round(steps / (step_time + reset_time), 1),
        "episodes_finished": resets,
        "mean_episode_return": float(np.mean(episode_returns)) if episode_returns else None,
    }


def print_report(result: Dict[str, Any]) -> None:
    cfg = result["config"]
    print("Task: DreamerSAC/MetaDrive-CC-v0 (paper Sec. 4.1) on MetaDrive 0.4.3")
    print(f"  scenario set     : {result['scenario_set']} (map seeds {result['seeds'][0]}..{result['seeds'][1]})")
    print(f"  map              : {cfg['long_map'] if result['scenario_set'] == 'long' else cfg['map']}, "
          f"traffic density {cfg['traffic_density']}, horizon {cfg['horizon']}, decision_repeat {cfg['decision_repeat']}")
    print(f"  image source     : {cfg['image_source']} {cfg['image_size']}x{cfg['image_size']}")
    print(f"  reward           : beta_d={cfg['beta_d']} beta_s={cfg['beta_s']} beta_c={cfg['beta_c']} "
          f"r_success={cfg['success_reward']} p_crash={cfg['crash_penalty']} p_out={cfg['out_of_road_penalty']}")
    print("Spaces:")
    for k, s in result["spaces"]["observation"].items():
        print(f"  obs[{k!r}]: shape {tuple(s['shape'])} dtype {s['dtype']} range [{s['low']}, {s['high']}]")
    a = result["spaces"]["action"]
    print(f"  action: shape {tuple(a['shape'])} range {a['low']}..{a['high']} (steering, throttle/brake)")
    print(f"Speed ({result['steps']} steps, {result['policy']} policy):")
    print(f"  construct {result['construct_s']} s, first reset {result['first_reset_s']} s")
    print(f"  env.step only : {result['env_step_per_s']} steps/s")
    print(f"  with resets   : {result['with_resets_per_s']} steps/s ({result['episodes_finished']} episodes)")


def main(args) -> int:
    from dreamer_sac.config import apply_overrides, parse_set_args

    cfg = EnvConfig()
    apply_overrides(cfg, parse_set_args(args.set or []))
    cfg.validate()
    result = measure(cfg, scenarios=args.scenarios, steps=args.steps, policy=args.policy)
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        print_report(result)
    return 0
