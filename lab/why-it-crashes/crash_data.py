"""Issue 12, cause 6: how much vehicle-crash data the world model has, and what the crashes look like.

    python lab/why-it-crashes/crash_data.py replay RUN_DIR [--out OUT.json]
        terminal-penalty rows (r_term = -p, terminated) of RUN_DIR/replay per window of env steps,
        split by whether any LiDAR ray hit something within 6 m at that row (a vehicle crash; an
        out-of-road ending has no such hit), with the speed there, and the replay's speed percentiles.
    python lab/why-it-crashes/crash_data.py geometry CKPT [--episodes N] [--out OUT.json]
        drive CKPT's deterministic policy on test scenarios 0..N-1; at every vehicle crash, where the
        traffic within 15 m (longitudinal) x 5 m (lateral) was at the decision before it (ego frame)
        and the ego's speed and action there.

Row layout as dreamer_sac/data.py (row t: o_t, a_t, r_t); LiDAR rays = vector[:120], ray k at
3k degrees counter-clockwise from straight ahead, scaled by the 50 m range; speed = vector[120] * 80.
"""

from __future__ import annotations

import argparse
import glob
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

RAYS, RANGE_M, VMAX = 120, 50.0, 80.0
VEHICLE_HIT_M = 6.0
WINDOWS = ((0, 2500), (2500, 5000), (5000, 7500), (7500, 10000), (10000, 10 ** 9))


def penalty_rows(r_term: np.ndarray, terminated: np.ndarray) -> np.ndarray:
    """Rows whose transition ended the episode with a terminal penalty (crash or out of road)."""
    return (r_term < 0) & (terminated > 0.5)


def vehicle_crash_rows(vector: np.ndarray, r_term: np.ndarray, terminated: np.ndarray) -> np.ndarray:
    """Penalty rows with a LiDAR hit within VEHICLE_HIT_M at that row: a vehicle crash (an
    out-of-road ending has no such hit)."""
    return penalty_rows(r_term, terminated) & (vector[:, :RAYS].min(1) * RANGE_M < VEHICLE_HIT_M)


def replay_summary(run: Path) -> dict:
    files = sorted(glob.glob(str(run / "replay" / "chunk_*.npz")))
    if not files:
        raise SystemExit(f"{run}/replay holds no chunk_*.npz")
    cols = {k: np.concatenate([np.load(f)[k] for f in files]) for k in ("vector", "r_term", "terminated", "is_last")}
    speed = cols["vector"][:, RAYS] * VMAX
    term = np.where(penalty_rows(cols["r_term"], cols["terminated"]))[0]
    vehicle = vehicle_crash_rows(cols["vector"], cols["r_term"], cols["terminated"])
    step = np.cumsum(cols["is_last"] < 0.5)  # env steps (transition rows) up to each row
    out = {"run": str(run), "rows": int(len(speed)), "windows": []}
    for lo, hi in WINDOWS:
        sel = term[(step[term] > lo) & (step[term] <= hi)]
        if not len(sel) and lo >= step[-1]:
            continue
        veh = sel[vehicle[sel]]
        out["windows"].append({"env_steps": [lo, min(hi, int(step[-1]))], "penalty_rows": int(len(sel)),
                               "vehicle_crash_rows": int(len(veh)),
                               "speed_kmh_at_vehicle_crashes": [round(float(s), 1) for s in speed[veh]]})
    moving = speed[cols["is_last"] < 0.5]
    out["speed_kmh_percentiles"] = {str(q): round(float(np.percentile(moving, q)), 1) for q in (50, 90, 99)}
    return out


def geometry(ckpt: str, episodes: int) -> dict:
    import dreamer_sac

    run = dreamer_sac.load(ckpt, device="cpu")
    env = dreamer_sac.make_env(run.config.env, scenarios="test")
    policy = dreamer_sac.Policy(run.agent)
    crashes, ends = [], []
    try:
        for sc in range(episodes):
            obs, info = env.reset(options={"scenario": sc})
            policy.reset()
            while True:
                action = policy.act(obs)
                v = env.vehicle
                near = [{"lon_m": round(o["lon_m"], 2), "lat_m": round(o["lat_m"], 2), "speed_kmh": round(o["speed_kmh"], 1)}
                        for o in env.traffic() if abs(o["lon_m"]) < 15 and abs(o["lat_m"]) < 5]
                before = {"ego_speed_kmh": round(float(v.speed_km_h), 1), "action": [round(float(a), 3) for a in action],
                          "lidar_min_m": round(float(obs["vector"][:RAYS].min() * RANGE_M), 2), "traffic": near}
                obs, reward, terminated, truncated, info = env.step(action)
                if terminated or truncated:
                    break
            ends.append("crash" if info["crash"] else "out_of_road" if info["out_of_road"] else
                        "arrival" if info["arrive_dest"] else "time_out")
            if info["crash"]:
                crashes.append({"scenario": sc, "distance_m": round(float(info["distance"]), 1), "decision_before": before})
    finally:
        env.close()
    ahead = [c for c in crashes if any(t["lon_m"] > 0 and abs(t["lat_m"]) < 2.5 for t in c["decision_before"]["traffic"])]
    return {"checkpoint": ckpt, "step": run.step, "episodes": episodes, "ends": ends, "crashes": crashes,
            "crashes_with_a_car_ahead_in_lane_before": len(ahead)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("replay")
    r.add_argument("run", type=Path)
    r.add_argument("--out", type=Path)
    g = sub.add_parser("geometry")
    g.add_argument("checkpoint")
    g.add_argument("--episodes", type=int, default=10)
    g.add_argument("--out", type=Path)
    args = p.parse_args(argv)
    out = replay_summary(args.run) if args.cmd == "replay" else geometry(args.checkpoint, args.episodes)
    text = json.dumps(out, indent=1)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        tmp = args.out.with_suffix(args.out.suffix + ".tmp")
        tmp.write_text(text)
        tmp.replace(args.out)
    print(text if args.cmd == "replay" else json.dumps({k: v for k, v in out.items() if k != "crashes"}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
