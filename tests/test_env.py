"""The paper's driving task on real MetaDrive (CPU, physics-only + top-down image)."""

from __future__ import annotations

import os

import numpy as np
import pytest

from dreamer_sac.envs import ENV_ID, SCENARIO_SETS, EnvConfig
from dreamer_sac.envs.rewards import efficiency_reward, lane_reward, terminal_reward

pytestmark = pytest.mark.simulator


# ----------------------------------------------------------------------------- pure reward math
@pytest.mark.parametrize("forward", [True, False])
def test_reward_functions_hand_computed(forward):
    # 2.0 m progress at 40 km/h of 80: 1.0 * 2.0 + 0.1 * 0.5 = 2.05 (Eq. 3), 0 when driving backwards.
    assert efficiency_reward(2.0, 40.0, 80.0, forward, 1.0, 0.1) == pytest.approx(2.05 if forward else 0.0)
    # 0.7 m off centre on a 3.5 m lane: -1.0 * 0.7 / 3.5 = -0.2 (Eq. 4), symmetric in the sign of y.
    assert lane_reward(-0.7, 3.5, 1.0) == pytest.approx(-0.2)
    assert lane_reward(0.7, 3.5, 1.0) == pytest.approx(-0.2)
    assert terminal_reward(True, False, False, 10, 40, 40) == 10
    assert terminal_reward(False, True, False, 10, 40, 40) == -40
    assert terminal_reward(False, False, True, 10, 40, 40) == -40
    assert terminal_reward(False, True, True, 10, 40, 40) == -40  # counted once
    assert terminal_reward(False, False, False, 10, 40, 40) == 0
    # |y| / w capped at 1: 7 m (two lane widths) and 30 m both give -1.0 * 1 = -1.0, never less
    assert lane_reward(7.0, 3.5, 1.0) == pytest.approx(-1.0)
    assert lane_reward(-30.0, 3.5, 2.0) == pytest.approx(-2.0)


def test_checkpoint_update_range_covers_one_decision_at_top_speed():
    from dreamer_sac.envs.driving import checkpoint_update_range

    # 5 m (MetaDrive) + 80 / 3.6 m/s * 20 frames * 0.02 s = 5 + 8.888... m
    assert checkpoint_update_range(80.0, 20) == pytest.approx(5.0 + 80.0 / 3.6 * 0.4)
    assert checkpoint_update_range(80.0, 5) == pytest.approx(5.0 + 80.0 / 3.6 * 0.1)


# ----------------------------------------------------------------------------- spaces
def test_spaces_and_dtypes(driving_env):
    env = driving_env()
    obs, info = env.reset(options={"scenario": 0})
    assert set(obs) == {"image", "vector"}
    assert obs["image"].shape == (5, 84, 84) and obs["image"].dtype == np.uint8
    assert obs["vector"].shape == (125,) and obs["vector"].dtype == np.float32
    assert env.observation_space.contains(obs)
    assert env.action_space.shape == (2,)
    assert np.all(env.action_space.low == -1) and np.all(env.action_space.high == 1)
    # nothing near the ego at the start of scenario 0: most LiDAR rays see nothing (value 1.0)
    assert np.mean(obs["vector"][:120] == 1.0) > 0.5
    obs, reward, terminated, truncated, info = env.step(np.array([0.0, 0.5]))
    assert env.observation_space.contains(obs)
    for key in ("r_eff", "r_lane", "r_term", "crash", "out_of_road", "arrive_dest", "route_completion",
                "distance", "speed_kmh"):
        assert key in info


def test_registered_with_gymnasium():
    import gymnasium as gym

    assert ENV_ID in gym.registry


# ----------------------------------------------------------------------------- reward on a scripted drive
def test_straight_drive_reward_matches_hand_computation(driving_env):
    """On the start block (a straight lane along +x) at steady throttle:
    R_eff = (x_t - x_{t-1}) + 0.1 v / v_max and R_lane = -|y| / 3.5 (Eqs. 3, 4), R_term = 0."""
    env = driving_env()
    env.reset(options={"scenario": 0})
    vehicle = env.vehicle
    lane = vehicle.lane
    assert abs(lane.heading_theta_at(0.0)) < 1e-6, "scenario 0 should start on a straight lane along +x"
    total_checked = 0
    for step in range(12):
        x_prev, _ = lane.local_coordinates(vehicle.position)
        obs, reward, terminated, truncated, info = env.step(np.array([0.0, 0.4]))
        x_now, y_now = lane.local_coordinates(vehicle.position)
        expected_eff = (x_now - x_prev) + 0.1 * vehicle.speed_km_h / 80.0
        assert info["r_eff"] == pytest.approx(expected_eff, rel=1e-6, abs=1e-9)
        assert info["r_lane"] == pytest.approx(-abs(y_now) / 3.5, abs=1e-9)
        assert info["r_term"] == 0.0
        assert reward == pytest.approx(info["r_eff"] + info["r_lane"] + info["r_term"])
        assert not terminated and not truncated
        total_checked += 1
    # the speed entry of the vector is speed / v_max
    assert obs["vector"][120] == pytest.approx(vehicle.speed_km_h / 80.0, rel=1e-5)
    assert obs["vector"][123] == pytest.approx(0.4)  # previous throttle
    assert total_checked == 12
    assert info["distance"] > 0 and info["speed_kmh"] > 5


def test_departure_terminates_with_minus_40(driving_env):
    env = driving_env()
    env.reset(options={"scenario": 0})
    for _ in range(200):
        obs, reward, terminated, truncated, info = env.step(np.array([1.0, 1.0]))  # hard left, full throttle
        if terminated or truncated:
            break
    assert terminated and not truncated
    assert info["out_of_road"] and not info["crash"]
    assert info["r_term"] == -40.0
    # the terminal penalty is ADDED to the dense terms (MetaDrive would replace them)
    assert reward == pytest.approx(info["r_eff"] + info["r_lane"] - 40.0)


def test_collision_terminates_with_minus_40(driving_env):
    from metadrive.component.vehicle.base_vehicle import BaseVehicle

    env = driving_env()
    env.reset(options={"scenario": 0})
    md = env.metadrive
    ego = env.vehicle
    others = [v for v in md.engine.get_objects(lambda o: isinstance(o, BaseVehicle)).values() if v is not ego]
    assert others, "scenario 0 should have traffic"
    target = others[0]
    lane = target.lane
    s, _ = lane.local_coordinates(target.position)
    ego.set_position(lane.position(max(s - 12.0, 0.0), 0.0))
    ego.set_heading_theta(lane.heading_theta_at(max(s - 12.0, 0.0)))
    for _ in range(60):
        obs, reward, terminated, truncated, info = env.step(np.array([0.0, 1.0]))
        if terminated or truncated:
            break
    assert terminated and info["crash"]
    assert info["r_term"] == -40.0
    assert reward == pytest.approx(info["r_eff"] + info["r_lane"] - 40.0)


def test_navigation_follows_a_fast_car_onto_the_next_road(driving_env):
    """MetaDrive localises once per decision and moves its reference road on only if the car is then
    within CKPT_UPDATE_RANGE (stock: 5 m) of the next road's start. At 72 km/h one decision of 20
    frames covers ~8 m, so with the stock range the car enters the next road beyond the window and
    the reference road stays behind (seen on test scenario 17: r_lane = -7871 over one episode, route
    completion frozen). Our navigation's window covers one decision at top speed."""
    from dreamer_sac.envs.driving import checkpoint_update_range

    env = driving_env()
    env.reset(options={"scenario": 0})
    vehicle = env.vehicle
    nav = vehicle.navigation
    assert nav.CKPT_UPDATE_RANGE == pytest.approx(checkpoint_update_range(80.0, 20))
    first = nav.current_ref_lanes[0]
    start_road = nav.current_road
    s0 = first.length - 1.0  # 1 m before the end of the first road, at 20 m/s along the lane
    vehicle.set_position(first.position(s0, 0.0))
    vehicle.set_heading_theta(first.heading_theta_at(s0))
    vehicle.set_velocity(first.heading_at(s0), 20.0)
    entered_beyond_stock_window = False
    for _ in range(3):
        obs, reward, terminated, truncated, info = env.step(np.array([0.0, 0.5]))
        assert not terminated
        on_next_road = vehicle.lane.index[:2] != (start_road.start_node, start_road.end_node)
        long_on_lane, lateral = vehicle.lane.local_coordinates(vehicle.position)
        if on_next_road and long_on_lane > 5.0:
            entered_beyond_stock_window = True
        # the car on the route is always on a reference lane, and Eq. 4 is measured on it
        assert vehicle.lane in nav.current_ref_lanes
        assert info["r_lane"] == pytest.approx(-abs(lateral) / vehicle.lane.width, abs=1e-9)
    assert entered_beyond_stock_window, "the scripted drive should skip MetaDrive's stock 5 m window"
    assert nav.current_road != start_road


def test_horizon_truncates(driving_env):
    env = driving_env(EnvConfig(horizon=6))
    env.reset(options={"scenario": 0})
    flags = []
    for _ in range(6):
        _, _, terminated, truncated, _ = env.step(np.array([0.0, 0.0]))  # stand still: no crash, no departure
        flags.append((terminated, truncated))
    assert flags[:5] == [(False, False)] * 5
    assert flags[5] == (False, True)


# ----------------------------------------------------------------------------- scenarios
def _fingerprint(env) -> tuple:
    """Geometry of the generated road: route length and each block's lane curvature."""
    from metadrive.component.lane.circular_lane import CircularLane

    lanes = env.metadrive.current_map.road_network.get_all_lanes()
    curves = sorted(round(float(l.radius), 2) for l in lanes if isinstance(l, CircularLane))
    return (round(env.vehicle.navigation.total_length, 2), tuple(curves))


def test_scenario_sets_are_disjoint(driving_env):
    assert SCENARIO_SETS["train"][1] == 10 and SCENARIO_SETS["test"][1] == 50 and SCENARIO_SETS["long"][1] == 50
    assert SCENARIO_SETS["val"][1] == 20
    seeds = {name: set(range(start, start + n)) for name, (start, n) in SCENARIO_SETS.items()}
    names = sorted(seeds)
    for i, a in enumerate(names):  # every pair, val included: the val maps choose, the others train or score
        for b in names[i + 1:]:
            assert not (seeds[a] & seeds[b]), f"map seeds of {a} and {b} overlap"
    prints = {}
    for name in ("train", "test", "val"):
        env = driving_env(scenarios=name)
        prints[name] = {_fingerprint(env.reset(options={"scenario": i}) and env) for i in range(SCENARIO_SETS[name][1])}
    assert len(prints["train"]) == 10, "the 10 training maps should all differ"
    assert len(prints["test"]) == 50, "the 50 test maps should all differ"
    assert len(prints["val"]) == 20, "the 20 val maps should all differ"
    assert not (prints["train"] & prints["test"])
    assert not (prints["val"] & prints["train"]) and not (prints["val"] & prints["test"]), \
        "a val map is also a train or test map: selection would see the maps it must not"
    env = driving_env(scenarios="long")
    lengths = []
    for i in range(5):
        _, info = env.reset(options={"scenario": i})
        lengths.append(info["route_length"])
    # the long road is ~3x the CC route (CC mean 366 m on train seeds; see docs/environment.md)
    assert 2.4 < np.mean(lengths) / 366.0 < 3.6
    # and is another road than every val map (their routes are CC's length)
    assert min(lengths) > 2.0 * 366.0


def test_reset_seed_picks_reproducible_scenarios(driving_env):
    env = driving_env()
    a = [env.reset(seed=7 if i == 0 else None)[1]["scenario"] for i in range(5)]
    b = [env.reset(seed=7 if i == 0 else None)[1]["scenario"] for i in range(5)]
    assert a == b
    with pytest.raises(ValueError, match="outside"):
        env.reset(options={"scenario": 10})


def test_determinism_same_scenario_same_actions(driving_env):
    env = driving_env()
    rng = np.random.default_rng(0)
    actions = rng.uniform(-0.3, 1.0, size=(25, 2)).astype(np.float32)
    actions[:, 0] *= 0.2

    def rollout(scenario):
        obs, _ = env.reset(options={"scenario": scenario})
        frames = [obs]
        for a in actions:
            obs, r, te, tr, _ = env.step(a)
            frames.append(obs)
            if te or tr:
                break
        return frames

    first = rollout(3)
    rollout(5)  # another scenario in between must not leak state
    second = rollout(3)
    assert len(first) == len(second)
    for x, y in zip(first, second):
        np.testing.assert_array_equal(x["image"], y["image"])
        np.testing.assert_array_equal(x["vector"], y["vector"])


def test_random_start_spawns_along_the_route_to_the_same_destination(driving_env):
    env = driving_env()
    _, info = env.reset(options={"scenario": 2})
    full, start_pos = info["route_length"], np.asarray(env.vehicle.position)
    final_road = env.vehicle.navigation.checkpoints[-2:]
    _, info = env.reset(options={"scenario": 2, "start": 0.75})
    startable = full - env.START_END_MARGIN_M
    # scenario 2's point at 3/4 is clear of traffic (its halfway point is not): the first try holds
    # (start_m is measured on the shortest lane of each road, the lengths the target was placed on)
    assert info["start_m"] == pytest.approx(0.75 * startable, abs=1.0)
    # MetaDrive's route now begins at the start of the spawn road, and still ends where it did
    assert full - info["start_m"] - 1.0 <= info["route_length"] < full
    assert env.vehicle.navigation.checkpoints[-2:] == final_road, "the destination must stay the route's own"
    assert np.linalg.norm(np.asarray(env.vehicle.position) - start_pos) > 0.3 * full  # straight-line distance
    assert all(o["distance_m"] >= env.START_CLEARANCE_M for o in env.traffic())
    _, _, _, _, step = env.step(np.array([0.0, 0.3], np.float32))
    assert step["start_m"] == info["start_m"] and not step["crash"]
    # the spawn config is restored: the next plain reset starts at the beginning again
    _, info = env.reset(options={"scenario": 2})
    assert info["start_m"] == 0.0 and info["route_length"] == pytest.approx(full)
    np.testing.assert_allclose(env.vehicle.position, start_pos, atol=4.0)  # MetaDrive draws the lane


def test_random_start_applies_to_the_training_set_only(driving_env):
    env = driving_env(EnvConfig(random_start=1.0), scenarios="train")
    starts = [env.reset(seed=s)[1]["start_m"] for s in range(3)]
    assert sum(m > 0.0 for m in starts) >= 2  # a start may fall back to the beginning when crowded
    assert env.reset(seed=1)[1]["start_m"] == starts[1], "the same seed gives the same start"
    env = driving_env(EnvConfig(random_start=1.0), scenarios="test")
    assert [env.reset(seed=s)[1]["start_m"] for s in range(3)] == [0.0, 0.0, 0.0]


# ----------------------------------------------------------------------------- top-down orientation
def _road_gradient_angle(image: np.ndarray) -> float:
    """Dominant intensity-gradient direction (deg) of the road channel near the ego; 0 = horizontal
    gradients, i.e. a road running vertically through the image."""
    patch = image.astype(np.float64)[28:56, 28:56]
    gy, gx = np.gradient(patch)
    return float(0.5 * np.degrees(np.arctan2(2 * (gx * gy).sum(), (gx ** 2).sum() - (gy ** 2).sum())))


def test_topdown_is_heading_up_at_every_heading(driving_env):
    from metadrive.component.lane.circular_lane import CircularLane

    env = driving_env()
    env.reset(options={"scenario": 0})
    md, vehicle = env.metadrive, env.vehicle
    observation = next(iter(md.observations.values()))
    headings = []
    for lane in md.current_map.road_network.get_all_lanes():
        if not isinstance(lane, CircularLane):
            continue
        for frac in (0.1, 0.5, 0.9):
            s = lane.length * frac
            vehicle.set_position(lane.position(s, 0.0))
            vehicle.set_heading_theta(lane.heading_theta_at(s))
            angle = _road_gradient_angle(observation.observe(vehicle)["image"][0])
            headings.append(np.degrees(lane.heading_theta_at(s)))
            assert abs(angle) < 6.0, f"road not vertical at heading {headings[-1]:.0f} deg (angle {angle:.1f})"
    assert np.ptp(headings) > 45, "the check should cover a wide range of headings"
    # a tilt of the ego against a straight road shows up as the same tilt of the road in the image
    from metadrive.component.lane.straight_lane import StraightLane

    lane = next(l for l in md.current_map.road_network.get_all_lanes() if isinstance(l, StraightLane))
    s = lane.length / 2
    for tilt in (-30.0, 20.0):
        vehicle.set_position(lane.position(s, 0.0))
        vehicle.set_heading_theta(lane.heading_theta_at(s) + np.radians(tilt))
        angle = _road_gradient_angle(observation.observe(vehicle)["image"][0])
        assert angle == pytest.approx(tilt, abs=6.0)


def test_past_positions_lie_behind_the_ego(driving_env):
    env = driving_env()
    env.reset(options={"scenario": 0})
    for _ in range(15):
        obs, *_ = env.step(np.array([0.0, 0.6]))
    rows, cols = np.nonzero(obs["image"][1])
    assert len(rows) >= 2
    assert np.all(rows >= 42), "past positions must be below the centre (heading up)"
    assert np.all(np.abs(cols - 42) <= 2), "driving straight: the trail is vertical"


def test_ego_yaw_rate_is_signed(driving_env):
    env = driving_env()
    env.reset(options={"scenario": 0})
    for _ in range(6):
        env.step(np.array([0.0, 0.8]))
    left = [env.step(np.array([0.6, 0.3]))[0]["vector"][124] for _ in range(3)]
    env.reset(options={"scenario": 0})
    for _ in range(6):
        env.step(np.array([0.0, 0.8]))
    right = [env.step(np.array([-0.6, 0.3]))[0]["vector"][124] for _ in range(3)]
    assert min(left) > 0.02 and max(right) < -0.02, (left, right)
    assert -1.0 <= min(right) and max(left) <= 1.0


# ----------------------------------------------------------------------------- RGB and offline use
def test_missing_rgb_assets_give_clear_error(tmp_path, monkeypatch):
    from metadrive.engine.asset_loader import AssetLoader

    from dreamer_sac.envs.driving import MetaDriveCCEnv, RGBAssetsMissingError

    monkeypatch.setattr(AssetLoader, "asset_path", tmp_path / "no-assets")
    with pytest.raises(RGBAssetsMissingError, match="pull_asset"):
        MetaDriveCCEnv(EnvConfig(image_source="rgb"))


def test_physics_only_writes_nothing_into_site_packages(driving_env):
    import metadrive

    root = os.path.dirname(metadrive.__file__)

    def snapshot():
        out = {}
        for base, dirs, files in os.walk(root):
            dirs[:] = [d for d in dirs if d != "__pycache__"]
            for f in files:
                if not f.endswith(".pyc"):
                    p = os.path.join(base, f)
                    out[p] = os.stat(p).st_mtime_ns
        return out

    before = snapshot()
    env = driving_env(EnvConfig(horizon=7))
    env.reset(options={"scenario": 1})
    env.step(np.array([0.0, 0.5]))
    after = snapshot()
    assert before == after
    assert not os.path.exists(os.path.join(root, "assets.zip"))


# ----------------------------------------------------------------------------- workers
def test_worker_runs_env_and_reports_death():
    from dreamer_sac.envs.workers import EnvFactory, EnvWorker, WorkerError

    worker = EnvWorker(EnvFactory(EnvConfig(horizon=20), "test"), timeout=30)
    try:
        obs, info = worker.reset(options={"scenario": 2})
        assert info["map_seed"] == 1002 and obs["image"].shape == (5, 84, 84)
        obs, r, te, tr, info = worker.step(np.array([0.0, 0.3]))
        assert isinstance(r, float)
        os.kill(worker.pid, 9)
        with pytest.raises(WorkerError, match="died|gone"):
            worker.step(np.array([0.0, 0.3]))
        worker.restart()
        assert worker.restarts == 1
        obs, info = worker.reset(options={"scenario": 2})
        assert info["map_seed"] == 1002
    finally:
        worker.close()


_ORPHAN_PARENT = """
import sys, time
from dreamer_sac.envs.config import EnvConfig
from dreamer_sac.envs.workers import EnvFactory, EnvWorker
if __name__ == "__main__":
    worker = EnvWorker(EnvFactory(EnvConfig(horizon=20), "test"), timeout=30)
    print("ready", worker.pid, flush=True)
    time.sleep(600)
"""


def _children(pid: int) -> list:
    kids = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as f:
                    if int(f.read().rsplit(")", 1)[1].split()[1]) == pid:
                        kids.append(int(entry))
            except (OSError, ValueError, IndexError):
                pass
    return kids


def _wait_gone(pids, seconds: float) -> list:
    import time

    deadline = time.monotonic() + seconds
    alive = list(pids)
    while alive and time.monotonic() < deadline:
        time.sleep(0.5)
        alive = [p for p in alive if os.path.exists(f"/proc/{p}") and
                 open(f"/proc/{p}/stat").read().rsplit(")", 1)[1].split()[0] != "Z"]
    return alive


@pytest.mark.parametrize("when", ["during_start", "after_start"])
def test_worker_exits_when_its_parent_is_killed(tmp_path, when):
    """A trainer stopped with SIGTERM runs no clean-up; its simulator worker must not live on. It
    ends on the closed pipe (after finishing a start in progress: minutes on a loaded machine)."""
    import subprocess
    import sys
    import time

    script = tmp_path / "parent.py"
    script.write_text(_ORPHAN_PARENT)
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    parent = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True,
                              env={**os.environ, "PYTHONPATH": root})
    try:
        if when == "after_start":
            line = parent.stdout.readline()
            assert line.startswith("ready"), line
        deadline = time.monotonic() + 60
        kids = []
        while not kids and time.monotonic() < deadline:
            time.sleep(0.2)
            kids = _children(parent.pid)
        assert kids, "the parent started no worker"
        time.sleep(1.0)
        kids = _children(parent.pid)
        parent.terminate()
        parent.wait(30)
        assert _wait_gone(kids, 300) == [], f"worker processes {kids} outlived their parent by 300 s"
    finally:
        if parent.poll() is None:
            parent.kill()
        for pid in _children(parent.pid):
            os.kill(pid, 9)


def test_scripted_action_follows_the_lane_at_the_target_speed(driving_env):
    """The scripted prefill policy (train.prefill_policy=scripted) on the real task: it stays on
    the road and approaches the target speed on the straight start block."""
    env = driving_env()
    env.reset(options={"scenario": 0})
    for _ in range(15):
        action = env.scripted_action(30.0)
        assert action.shape == (2,) and action.dtype == np.float32 and np.all(np.abs(action) <= 1.0)
        obs, reward, terminated, truncated, info = env.step(action)
        assert not info["out_of_road"]
        if terminated:
            break
    assert 20.0 < info["speed_kmh"] < 40.0
