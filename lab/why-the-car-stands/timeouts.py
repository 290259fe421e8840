"""Why episodes time out a few metres before the destination (issue 12, cause 7).

Re-drives chosen test scenarios of a checkpoint with the deterministic policy in this process (the
same episodes as ``dreamer-sac eval``: resets are bit-identical) and records what MetaDrive's arrival
test sees; asks the world model and the critic what they expect of driving on at the stop; forces a
gentle throttle there to see whether MetaDrive then reports the arrival; and reads what the world
model predicts on the run's own replay at its arrival and penalty steps. Writes one JSON.

    python lab/why-the-car-stands/timeouts.py CKPT --eval EVAL.json --run RUN_DIR --out OUT.json

``--eval``: the ``dreamer-sac eval`` JSON of CKPT on the test set (its time-out episodes are traced
step by step, its arrivals summarised); ``--run``: the run directory whose replay the model learned
from. Needs no GPU; about 5 minutes for 50 episodes on a loaded 2-core machine.

MetaDrive's arrival test (metadrive/envs/metadrive_env.py ``_is_arrive_destination``): with
``long, lat = final_lane.local_coordinates(position)``, arrival iff
``final_lane.length - 5 < long < final_lane.length + 5`` and ``w/2 >= lat >= (0.5 - n) w``
(``final_lane`` = the last lane of the route's last road, n lanes of width w: every lane of the
final road is accepted).
"""

from __future__ import annotations

import argparse
import glob
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from dreamer_sac.training.evaluation import SECONDS_PER_DECISION, end_state  # noqa: E402

NEAR_END_M = 8.0  # "at the end": within this many metres of the end of the final lane
STOPPED_KMH = 1.5
PROBE_ACTIONS = {"brake": [0.0, -1.0], "coast": [0.0, 0.0], "throttle_0.3": [0.0, 0.3], "throttle_1": [0.0, 1.0]}
FORCED_ACTION = [0.0, 0.5]
LATE_COMPLETION = 0.85  # a stop beyond this route completion is probed too (not only within NEAR_END_M)


def lidar_min(vector: np.ndarray, lo_deg: float, hi_deg: float, rays: int = 120, range_m: float = 50.0) -> float:
    """Nearest LiDAR hit (m) over the rays at angles [lo, hi] (ray 0 straight ahead, counter-clockwise)."""
    ang = (np.arange(rays) * 360.0 / rays + 180.0) % 360.0 - 180.0
    return float(vector[:rays][(ang >= lo_deg) & (ang <= hi_deg)].min() * range_m)


class Recorder:
    def __init__(self, env):
        self.env, self.md = env, env.metadrive

    def dist_to_end(self):
        v = self.env.vehicle
        fl = v.navigation.final_lane
        if v.lane_index[:2] != fl.index[:2]:
            return None
        return float(fl.length - fl.local_coordinates(v.position)[0])

    def step_record(self, obs, action):
        v = self.env.vehicle
        nav = v.navigation
        fl = nav.final_lane
        long_f, lat_f = fl.local_coordinates(v.position)
        width, lanes = nav.get_current_lane_width(), nav.get_current_lane_num()
        traffic = self.env.traffic()
        nearest = min((o["distance_m"] for o in traffic), default=None)
        ahead = min((o["lon_m"] for o in traffic if o["lon_m"] > 0 and abs(o["lat_m"]) < 2.5), default=None)
        img = obs["image"]
        on_final = v.lane_index[:2] == fl.index[:2]
        return {
            "t": int(self.md.episode_step), "speed_kmh": round(float(v.speed_km_h), 2),
            "steer": None if action is None else round(float(action[0]), 3),
            "throttle": None if action is None else round(float(action[1]), 3),
            "lane": int(v.lane_index[2]), "on_final_road": bool(on_final),
            "long_on_lane": round(float(v.lane.local_coordinates(v.position)[0]), 2),
            "lane_length": round(float(v.lane.length), 2),
            "long_on_final_lane": round(float(long_f), 2), "lat_on_final_lane": round(float(lat_f), 2),
            "arrive_long_ok": bool(fl.length - 5 < long_f < fl.length + 5),
            "arrive_lat_ok": bool(width / 2 >= lat_f >= (0.5 - lanes) * width),
            "arrive_dest": bool(self.md._is_arrive_destination(v)),
            "dist_to_end_m": round(float(fl.length - long_f), 2) if on_final else None,
            "route_remaining_m": round(float(nav.total_length - nav.travelled_length), 2),
            "route_completion": round(float(nav.route_completion), 4),
            "lidar_front_min_m": round(lidar_min(obs["vector"], -15, 15), 1),
            "lidar_min_m": round(float(obs["vector"][:120].min() * 50), 1),
            "traffic_ahead_m": None if ahead is None else round(ahead, 1),
            "traffic_nearest_m": None if nearest is None else round(nearest, 1),
            "road_pixels_ahead": round(float((img[0, : img.shape[1] // 2] > 0).mean()), 3),
        }


def probe(agent, feat, obs_hist, act_hist, policy_action):
    """World-model heads and critic at this state for a few actions, and 8 imagined steps."""
    import torch

    import dreamer_sac

    wm = agent.world_model
    out = {}
    with torch.no_grad():
        for name, a in {"policy": policy_action, **PROBE_ACTIONS}.items():
            a = torch.as_tensor(np.asarray(a, np.float32))[None]
            h = wm.heads(feat, a)
            q1, q2 = agent.sac.critic(feat.float(), a)
            out[name] = {"action": [round(float(x), 3) for x in a[0]], "r_eff": round(float(h["r_eff"]), 3),
                         "r_lane": round(float(h["r_lane"]), 3), "r_term": round(float(h["r_term"]), 3),
                         "cont": round(float(h["cont"]), 4), "q_min": round(float(torch.minimum(q1, q2)), 2)}
    c = min(16, len(obs_hist))
    ctx = {"image": np.stack([o["image"] for o in obs_hist[-c:]]), "vector": np.stack([o["vector"] for o in obs_hist[-c:]]),
           "action": np.stack(act_hist[-(c - 1):]) if c > 1 else np.zeros((0, 2), np.float32)}
    for name, a in (("imagined_throttle_0.5", FORCED_ACTION), ("imagined_stand", [0.0, -0.3])):
        im = dreamer_sac.imagine(agent, ctx, np.tile(np.asarray(a, np.float32), (8, 1)))
        out[name] = {"r_term": [round(float(x), 2) for x in im.r_term], "cont": [round(float(x), 3) for x in im.cont]}
    return out


def drive(run, env, scenario, force_at_stop=False):
    """One episode; per-step records; with ``force_at_stop``: probe where the policy stops near
    the end and drive on with FORCED_ACTION from there."""
    import dreamer_sac

    rec = Recorder(env)
    obs, info = env.reset(options={"scenario": scenario})
    policy = dreamer_sac.Policy(run.agent)
    steps, obs_hist, act_hist = [rec.step_record(obs, None)], [obs], []
    out = {"scenario": scenario, "map_seed": int(info["map_seed"]), "route_length_m": round(info["route_length"], 2),
           "final_lane_length_m": round(float(env.vehicle.navigation.final_lane.length), 2)}
    forced = None
    while True:
        a = policy.act(obs)
        if force_at_stop and forced is None:
            d = rec.dist_to_end()
            near_end = d is not None and d < NEAR_END_M
            late = float(env.vehicle.navigation.route_completion) > LATE_COMPLETION
            if (near_end or late) and env.vehicle.speed_km_h < STOPPED_KMH:
                out["probe"] = {"t": int(env.metadrive.episode_step), "dist_to_end_m": None if d is None else round(d, 2),
                                "route_completion": round(float(env.vehicle.navigation.route_completion), 4),
                                "speed_kmh": round(float(env.vehicle.speed_km_h), 2),
                                **probe(run.agent, run.agent.world_model.feature(policy._state), obs_hist, act_hist, a)}
                forced = {"from_t": int(env.metadrive.episode_step), "action": FORCED_ACTION}
        if forced is not None:
            a = np.asarray(FORCED_ACTION, np.float32)
        obs, r, term, trunc, info = env.step(a)
        steps.append(rec.step_record(obs, a))
        obs_hist.append(obs)
        act_hist.append(np.asarray(a, np.float32))
        if term or trunc:
            break
    out.update(end=end_state({**info, "truncated": trunc}),
               length=len(steps) - 1, route_completion=round(info["route_completion"], 4),
               distance_m=round(info["distance"], 1), last_speed_kmh=round(info["speed_kmh"], 2))
    if forced is not None:
        forced["steps_to_arrival"] = out["length"] - forced["from_t"] if out["end"] == "arrival" else None
        forced["end"] = out["end"]
        out["forced"] = forced
    return out, steps


def end_stats(ep, steps):
    """The end of an episode: when it first came within NEAR_END_M / 10 m of the end, where and when
    it stopped for good, the closest it got, what was around it."""
    near = [s for s in steps if s["dist_to_end_m"] is not None and s["dist_to_end_m"] < 10.0]
    t10 = near[0]["t"] if near else None

    def stopped_for_good(s):  # stopped here and never above 2 km/h again (steps[t] is decision t)
        return s["speed_kmh"] < STOPPED_KMH and all(x["speed_kmh"] < 2.0 for x in steps[s["t"]:])

    stop = next((s for s in near if stopped_for_good(s)), None)
    # where it stopped for good anywhere on the route (it may be far from the final lane)
    anywhere = next((s for s in steps if stopped_for_good(s)), None)
    after = steps[t10:] if t10 is not None else []
    stall = steps[stop["t"] + 1:] if stop is not None else []  # the decisions after it stopped for good
    route = ep["route_length_m"]
    return {
        "stopped_anywhere": None if anywhere is None else {
            k: anywhere[k] for k in ("t", "route_completion", "route_remaining_m", "on_final_road", "lane",
                                     "long_on_lane", "lane_length", "dist_to_end_m", "lidar_front_min_m",
                                     "lidar_min_m", "traffic_ahead_m", "traffic_nearest_m", "road_pixels_ahead")},
        "stall_decisions": len(stall),
        "stall_throttle_mean": None if not stall else round(float(np.mean([s["throttle"] for s in stall])), 3),
        "stall_throttle_positive_share": None if not stall else round(float(np.mean([s["throttle"] > 0 for s in stall])), 3),
        "stall_creep_m": None if not stall else round(stop["dist_to_end_m"] - stall[-1]["dist_to_end_m"], 2),
        "t_within_10m": t10,
        "steps_from_10m_to_end": None if t10 is None else ep["length"] - t10,
        "steps_below_2kmh_within_10m": sum(1 for s in near if s["speed_kmh"] < 2.0),
        "t_stopped_for_good": None if stop is None else stop["t"],
        "dist_to_end_at_stop_m": None if stop is None else stop["dist_to_end_m"],
        "min_dist_to_end_m": None if not near else min(s["dist_to_end_m"] for s in near),
        "dist_to_end_last_m": steps[-1]["dist_to_end_m"],
        "lane_last": steps[-1]["lane"], "lat_on_final_lane_last": steps[-1]["lat_on_final_lane"],
        "arrive_lat_ok_last": steps[-1]["arrive_lat_ok"], "arrive_long_ok_last": steps[-1]["arrive_long_ok"],
        "lidar_front_min_after_10m_m": None if not after else min(s["lidar_front_min_m"] for s in after),
        "traffic_ahead_min_after_10m_m": min([s["traffic_ahead_m"] for s in after if s["traffic_ahead_m"] is not None],
                                             default=None),
        "road_pixels_ahead_last": steps[-1]["road_pixels_ahead"],
        "road_pixels_ahead_on_final_road_start": next((s["road_pixels_ahead"] for s in steps if s["on_final_road"]), None),
        "speed_needed_kmh": round(3.6 * (route - 5.0) / (300 * SECONDS_PER_DECISION), 1),
        "mean_speed_until_stop_kmh": None if stop is None else round(
            3.6 * ep["distance_m"] / (stop["t"] * SECONDS_PER_DECISION), 1),
        "mean_speed_kmh": round(3.6 * ep["distance_m"] / (ep["length"] * SECONDS_PER_DECISION), 1),
    }


def columns(steps, keys):
    return {k: [s[k] for s in steps] for k in keys}


TRACE_KEYS = ("t", "speed_kmh", "steer", "throttle", "lane", "long_on_lane", "lane_length", "long_on_final_lane",
              "lat_on_final_lane", "arrive_long_ok", "arrive_lat_ok", "arrive_dest", "dist_to_end_m",
              "route_remaining_m", "route_completion", "lidar_front_min_m", "lidar_min_m", "traffic_ahead_m",
              "traffic_nearest_m", "road_pixels_ahead")


def replay_check(run, run_dir):
    """r_term / cont predicted on the run's own replay (posterior, stored actions) at the terminal
    rows of every episode that arrived and of 12 random episodes that ended with a penalty."""
    import torch

    agent, wm = run.agent, run.agent.world_model
    cols = {}
    for f in sorted(glob.glob(f"{run_dir}/replay/chunk_*.npz")):
        z = np.load(f)
        for k in z.files:
            cols.setdefault(k, []).append(z[k])
    cols = {k: np.concatenate(v) for k, v in cols.items()}
    ends = np.flatnonzero(cols["is_last"])
    episodes = [(s, ends[ends >= s][0]) for s in np.flatnonzero(cols["is_first"]) if (ends >= s).any()]
    arrived = [(s, e) for s, e in episodes if (cols["r_term"][s:e] > 0).any()]
    penalised = [(s, e) for s, e in episodes if (cols["r_term"][s:e] < 0).any()]
    pick = np.random.default_rng(0).choice(len(penalised), size=min(12, len(penalised)), replace=False)
    out = {"rows": int(len(cols["r_term"])), "episodes": len(episodes), "arrival_rows": int((cols["r_term"] > 0).sum()),
           "penalty_rows": int((cols["r_term"] < 0).sum()), "terminal_rows": []}
    with torch.inference_mode():
        for s, e in arrived + [penalised[i] for i in sorted(pick)]:
            state, prev, preds = agent.initial_state(1), np.zeros((1, 2), np.float32), []
            for t in range(s, e):
                obs = {"image": cols["image"][t][None], "vector": cols["vector"][t][None]}
                _, state = agent.act(obs, prev, np.array([t == s]), state, explore=False)
                h = wm.heads(wm.feature(state), torch.as_tensor(cols["action"][t][None]))
                preds.append((float(h["r_term"]), float(h["cont"])))
                prev = cols["action"][t][None].astype(np.float32)
            true = float(cols["r_term"][e - 1])
            out["terminal_rows"].append({"kind": "arrival" if true > 0 else "penalty", "r_term_true": true,
                                         "terminated": int(cols["terminated"][e - 1]), "episode_length": int(e - s),
                                         "r_term_pred": round(preds[-1][0], 2), "cont_pred": round(preds[-1][1], 3),
                                         "max_r_term_pred_last5": round(max(p[0] for p in preds[-5:]), 2)})
    return out


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("checkpoint")
    p.add_argument("--eval", required=True, help="dreamer-sac eval JSON of the checkpoint on the test set")
    p.add_argument("--run", required=True, help="run directory (its replay)")
    p.add_argument("--out", required=True)
    p.add_argument("--trace-from-m", type=float, default=15.0, help="keep per-step rows from this distance to the end on")
    args = p.parse_args()
    import torch

    torch.set_num_threads(1)
    import dreamer_sac

    t0 = time.time()
    evaluation = json.load(open(args.eval))
    eps = evaluation["episodes"]
    timeouts = [i for i, e in enumerate(eps) if e["end"] == "time_out"]
    arrivals = [i for i, e in enumerate(eps) if e["end"] == "arrival"]
    run = dreamer_sac.load(args.checkpoint)
    env = dreamer_sac.make_env(run.config.env, scenarios="test")
    result = {"checkpoint": args.checkpoint, "eval": args.eval, "eval_summary": evaluation["summary"],
              "near_end_m": NEAR_END_M, "stopped_kmh": STOPPED_KMH, "forced_action": FORCED_ACTION,
              "time_outs": [], "arrivals": [], "forced": []}
    try:
        for i in timeouts:
            ep, steps = drive(run, env, i)
            assert ep["end"] == "time_out" and abs(ep["route_completion"] - eps[i]["route_completion"]) < 1e-3, \
                f"scenario {i} did not reproduce the evaluation: {ep} vs {eps[i]}"
            keep = [s for s in steps if s["dist_to_end_m"] is not None and s["dist_to_end_m"] < args.trace_from_m]
            if keep:
                keep = keep[: keep.index(next((s for s in keep if s["speed_kmh"] < STOPPED_KMH), keep[-1])) + 6] + [steps[-1]]
            else:  # it never came within --trace-from-m of the end: its last 20 decisions
                keep = steps[-20:]
            result["time_outs"].append({**ep, **end_stats(ep, steps), "steps": columns(keep, TRACE_KEYS)})
            print("time-out", i, {k: result["time_outs"][-1][k] for k in ("t_stopped_for_good", "dist_to_end_at_stop_m",
                                                                            "stopped_anywhere")}, flush=True)
        for i in arrivals:
            ep, steps = drive(run, env, i)
            result["arrivals"].append({**ep, **end_stats(ep, steps)})
        print("arrivals traced", flush=True)
        for i in timeouts:  # the same episodes, probed where the policy stops, then driven on by force
            ep, _ = drive(run, env, i, force_at_stop=True)
            result["forced"].append({k: ep[k] for k in ("scenario", "map_seed", "end", "length", "probe", "forced")
                                     if k in ep})
        print("probes done", flush=True)
    finally:
        env.close()
    result["replay"] = replay_check(run, args.run)
    result["seconds"] = round(time.time() - t0, 1)
    from dreamer_sac.utils.atomic import atomic_write_text

    atomic_write_text(args.out, json.dumps(result, separators=(",", ":")))
    print(f"wrote {args.out} ({Path(args.out).stat().st_size / 1024:.0f} KB) in {result['seconds']:.0f} s")


if __name__ == "__main__":
    main()
