"""Closed-loop episodes in highway-env with the suite's planner."""
import json

import gymnasium as gym
import numpy as np
import pytest

from sim.closedloop.env import ClosedLoopConfig, MapClosedLoopEnv
from sim.closedloop.runner import drive_episode, drive_episodes

# The ego starts at 25 m/s; at the 5 m/s^2 highway-env allows, it needs ~63 m to stop.
SHORT = dict(scenarios=("highway",), duration_s=8.0, vehicles_count=4, lanes=2)


@pytest.mark.slow
def test_brakes_for_a_stopped_car_with_the_ground_truth_map():
    env = MapClosedLoopEnv(ClosedLoopConfig(map_source="gt", **SHORT))
    result = drive_episode(env, seed=3, options={"stopped_car_ahead": 90.0})
    assert result["at_fault_collisions"] == 0
    assert result["final_speed"] < 1.0
    assert result["used_map"] == 1.0 and result["drivable_area_compliance"] == 1.0


@pytest.mark.slow
def test_a_map_without_the_ego_lane_is_recorded():
    # Dropout of every element: the planner gets an empty map and must fall back.
    env = MapClosedLoopEnv(ClosedLoopConfig(map_source="perturbed", perturbation="dropout", strength=1.0, **SHORT))
    result = drive_episode(env, seed=3, options={"stopped_car_ahead": 90.0})
    assert result["used_map"] == 0.0
    for key in ("score", "at_fault_collisions", "drivable_area_compliance", "progress", "min_ttc"):
        assert key in result


@pytest.mark.slow
def test_episodes_are_deterministic_under_a_seed():
    config = ClosedLoopConfig(map_source="gt", **{**SHORT, "duration_s": 3.0})
    first = drive_episode(MapClosedLoopEnv(config), seed=5)
    second = drive_episode(MapClosedLoopEnv(config), seed=5)
    assert first.pop("seconds").keys() == second.pop("seconds").keys()  # timings differ run to run
    assert first == second


@pytest.mark.slow
def test_the_idm_reference_is_driven_once_per_scene_whatever_the_map(monkeypatch):
    """Settings that differ only in the map under test share an episode's reference drive; a
    setting whose world differs drives its own."""
    from sim.closedloop import scenes

    drives = []
    drive = scenes._drive_idm_reference
    monkeypatch.setattr(scenes, "_REFERENCE_PROGRESS", {})
    monkeypatch.setattr(scenes, "_drive_idm_reference", lambda *args: drives.append(args) or drive(*args))
    world = {**SHORT, "duration_s": 2.0}
    for setting in ({"map_source": "gt"}, {"map_source": "none"},
                    {"map_source": "perturbed", "perturbation": "dropout", "strength": 0.5}):
        MapClosedLoopEnv(ClosedLoopConfig(**setting, **world)).reset(seed=5)
    assert len(drives) == 1
    env = MapClosedLoopEnv(ClosedLoopConfig(map_source="gt", **{**world, "vehicles_count": 3}))
    env.reset(seed=5)
    assert len(drives) == 2
    assert env.reference_progress == drive(*drives[-1])


@pytest.mark.slow
def test_parallel_episodes_equal_sequential_ones():
    """Two worker processes drive the same episodes, in the same order, as one process does."""
    config = ClosedLoopConfig(map_source="gt", **{**SHORT, "duration_s": 2.0})
    runs = [list(drive_episodes(config, [4, 5, 6], workers=workers, trace_seeds=[5], progress=False))
            for workers in (1, 2)]
    for (one, one_trace), (two, two_trace) in zip(*runs):
        one.pop("seconds"), two.pop("seconds")
        assert one == two
        assert (one_trace is None) == (two_trace is None) == (one["seed"] != 5)
    np.testing.assert_allclose(runs[0][1][1]["ego"], runs[1][1][1]["ego"])


@pytest.mark.slow
def test_settings_in_one_pool_equal_one_run_per_setting():
    """The benchmark drives every map setting's episodes in one pool; each setting's episodes
    must come out as a run of that setting alone gives them."""
    from sim.closedloop.runner import run_closed_loop, run_closed_loop_settings

    short = {**SHORT, "duration_s": 2.0}
    settings = {"gt": (ClosedLoopConfig(map_source="gt", **short), None),
                "dropout": (ClosedLoopConfig(map_source="perturbed", perturbation="dropout", strength=1.0, **short),
                            None)}
    pooled = run_closed_loop_settings(settings, episodes=3, seed=4, workers=2, progress=False)
    assert list(pooled) == ["gt", "dropout"]
    for name, (config, _) in settings.items():
        alone = run_closed_loop(config, episodes=3, seed=4, progress=False)
        assert [e["seed"] for e in pooled[name]["episodes"]] == [4, 5, 6]
        strip = [{k: v for k, v in e.items() if k != "seconds"} for e in alone["episodes"]]
        assert [{k: v for k, v in e.items() if k != "seconds"} for e in pooled[name]["episodes"]] == strip
        assert pooled[name]["summary"] == alone["summary"]
    assert [e["used_map"] for e in pooled["gt"]["episodes"]] == [1.0] * 3              # each setting its own env
    assert [e["used_map"] for e in pooled["dropout"]["episodes"]] == [0.0] * 3


@pytest.mark.slow
def test_settings_keep_the_episodes_an_interrupted_run_drove_and_drive_the_rest(tmp_path):
    """``done`` episodes are kept, not driven again, and each episode driven reaches
    ``on_result``; through a progress file (sim/closedloop/progress.py) the results are those
    of an uninterrupted run."""
    from sim.closedloop.progress import EpisodeLog, finished_episodes
    from sim.closedloop.runner import run_closed_loop_settings

    short = {**SHORT, "duration_s": 1.0}
    settings = {"gt": (ClosedLoopConfig(map_source="gt", **short), None),
                "none": (ClosedLoopConfig(map_source="none", **short), None)}
    whole = run_closed_loop_settings(settings, episodes=2, seed=3, progress=False)
    path = tmp_path / "progress.jsonl"
    with EpisodeLog(path, "k", [{"setting": "gt", "result": whole["gt"]["episodes"][0]}]) as log:
        log.append({"setting": "none", "result": whole["none"]["episodes"][1]})
    with path.open("a") as file:
        file.write('{"setting": "gt", "res')   # a line cut short by the kill
    kept = finished_episodes(path, "k")
    assert finished_episodes(path, "another key", log=lambda _: None) == []
    driven = []
    resumed = run_closed_loop_settings(settings, episodes=2, seed=3, progress=False,
                                       done={(r["setting"], r["result"]["seed"]): r["result"] for r in kept},
                                       on_result=lambda name, result: driven.append((name, result["seed"])))
    assert driven == [("gt", 4), ("none", 3)]
    for name in settings:
        assert [{k: v for k, v in e.items() if k != "seconds"} for e in resumed[name]["episodes"]] == \
            [{k: v for k, v in e.items() if k != "seconds"} for e in whole[name]["episodes"]]
        assert resumed[name]["summary"] == whole[name]["summary"]


def test_registered_environment_and_bad_config():
    env = gym.make("vmnbench/MapClosedLoop-v0", config=ClosedLoopConfig(**{**SHORT, "duration_s": 0.5}))
    observation, info = env.reset(seed=0)
    assert set(observation) == {"ego", "map", "forecasts", "tracks", "ego_pose"}
    assert observation["map"].of_class("divider") or observation["map"].of_class("boundary")
    done = False
    while not done:
        observation, _, crashed, finished, info = env.step(np.zeros(2))
        done = crashed or finished
    assert 0.0 <= info["metrics"]["score"] <= 1.0
    with pytest.raises(ValueError, match="map_source"):
        MapClosedLoopEnv(ClosedLoopConfig(map_source="pred-ish"))
    # a perturbed map at strength 0 (the default) would silently be the ground truth
    with pytest.raises(ValueError, match="strength above 0"):
        MapClosedLoopEnv(ClosedLoopConfig(map_source="perturbed"))
    with pytest.raises(ValueError, match="unknown 'shift'"):
        MapClosedLoopEnv(ClosedLoopConfig(map_source="perturbed", perturbation="shift", strength=1.0))
    with pytest.raises(ValueError, match="dropout takes a fraction"):
        MapClosedLoopEnv(ClosedLoopConfig(map_source="perturbed", perturbation="dropout", strength=1.5))


class OracleMapper:
    """A stand-in map model that returns the frame's ground truth, checking the sensor plumbing."""

    def __init__(self):
        self.frames = []

    def predict(self, frame):
        self.frames.append(frame)
        return frame.gt_map


@pytest.mark.slow
def test_pred_maps_come_from_live_sensor_frames():
    from sim.config import SensorConfig

    mapper = OracleMapper()
    sensors = SensorConfig(image_width=32, image_height=18, lidar_azimuths=128)
    config = ClosedLoopConfig(map_source="pred", perception_every=5, **{**SHORT, "duration_s": 2.0})
    result = drive_episode(MapClosedLoopEnv(config, map_model=mapper, sensors=sensors), seed=3)
    assert len(mapper.frames) == 5  # steps 0, 5, 10, 15 and 20 of the 2 s episode
    frame = mapper.frames[0]
    assert len(frame.cameras) == 6 and frame.cameras[0].image.shape == (18, 32, 3) and len(frame.lidar) > 100
    assert result["used_map"] == 1.0 and result["drivable_area_compliance"] == 1.0


PROCEDURAL = dict(scenarios=("proc_road",), duration_s=3.0, vehicles_count=4, crossings_per_km=40.0,
                  pedestrians_per_crossing_min=600.0)  # a walker steps onto each crossing every step


def test_procedural_road_brings_its_speed_limit_crossings_and_walkers():
    env = MapClosedLoopEnv(ClosedLoopConfig(map_source="gt", **PROCEDURAL))
    _, info = env.reset(seed=4)
    assert info["scenario"] == "proc_road" and info["speed_limit"] in (14.0, 20.0, 25.0, 30.0)
    assert env.static.crossings and env.walkers.crossings
    kinds = set()
    for _ in range(10):
        observation, _, crashed, _, _ = env.step(np.array([0.0, 0.0]))
        kinds |= {t.agent_type for t in observation["tracks"]}
        assert not crashed
    assert "pedestrian" in kinds and "car" in kinds
    ego, agents = env._traces()
    assert any(a.kind == "pedestrian" for a in agents)


def test_hitting_a_walker_is_an_at_fault_collision():
    """A walker steps out 9 m ahead of an ego that does not brake: the episode ends in a crash
    that the score counts against the ego."""
    from sim.traffic import Pedestrian

    env = MapClosedLoopEnv(ClosedLoopConfig(map_source="gt", **{**PROCEDURAL, "pedestrians_per_crossing_min": 0.0}))
    env.reset(seed=4)
    road, ego = env.highway.unwrapped.road, env.highway.unwrapped.vehicle
    ahead = np.array([np.cos(ego.heading), np.sin(ego.heading)])
    side = np.array([-ahead[1], ahead[0]])
    walker = Pedestrian(road, ego.position + 9.0 * ahead, ego.position + 9.0 * ahead + 3.0 * side, 1.0)
    walker.LENGTH = walker.WIDTH = 0.5
    road.objects.append(walker)
    env.walkers.walking.append(walker)
    for _ in range(30):
        _, _, crashed, finished, info = env.step(np.array([0.0, 0.0]))
        if crashed or finished:
            break
    assert crashed
    assert info["metrics"]["at_fault_collisions"] >= 1 and info["metrics"]["score"] == 0.0


@pytest.mark.slow
def test_procedural_ego_starts_on_a_lane_that_runs_to_the_roads_end():
    """The planner follows its lane and does not change lanes, so a generated road puts the ego
    on a lane that survives every lane drop and on-ramp merge."""
    from sim.closedloop.scenes import through_lanes

    env = MapClosedLoopEnv(ClosedLoopConfig(map_source="gt", **PROCEDURAL))
    narrowing = 0
    for seed in range(12):
        env.reset(seed=seed)
        network = env.highway.unwrapped.road.network
        ego = env.highway.unwrapped.vehicle
        first = len(network.graph["f0"]["f1"])
        through = through_lanes(network)
        narrowing += through < first
        assert ego.lane_index[:2] == ("f0", "f1") and ego.lane_index[2] < through
    assert narrowing > 0  # some of these roads lose lanes, so the check means something


@pytest.mark.slow
def test_an_episode_animates_into_a_gif(tmp_path):
    from PIL import Image

    from sim.closedloop.plots import animate_trace
    from sim.closedloop.runner import TRACE_FRAME_EVERY

    env = MapClosedLoopEnv(ClosedLoopConfig(map_source="gt", **{**SHORT, "duration_s": 2.0}))
    trace = {}
    result = drive_episode(env, seed=3, trace=trace)
    frames = trace["frames"]
    assert len(frames) == -(-result["steps"] // TRACE_FRAME_EVERY)
    assert all(f["boxes"][0][-1] == "ego" and f["seen"] for f in frames)
    assert any(len(f["boxes"]) > 1 for f in frames)  # other road users are drawn too
    path = tmp_path / "episode.gif"
    animate_trace(trace, result, path)
    with Image.open(path) as gif:
        assert gif.format == "GIF" and gif.n_frames == len(frames)
    with pytest.raises(ValueError, match="no frames"):
        animate_trace({**trace, "frames": []}, result, tmp_path / "empty.gif")


@pytest.mark.slow
def test_closed_loop_command_writes_the_trace_plot_and_the_gif(tmp_path):
    from eval.cli import main

    assert main(["closed-loop", "--config", "configs/quick.toml", "--map-source", "gt", "--episodes", "2",
                 "--plots", "1", "--gif", "--set", "closed_loop.duration_s=1.0", "--out", str(tmp_path)]) == 0
    assert sorted(p.name for p in (tmp_path / "figures").iterdir()) == ["episode-gt-000.gif", "trace-gt-000.png"]


def test_closed_loop_command_takes_the_perturbation_and_refuses_it_without_a_perturbed_map(tmp_path, capsys):
    from eval.cli import main

    common = ["closed-loop", "--config", "configs/quick.toml", "--episodes", "1", "--plots", "0",
              "--set", "closed_loop.duration_s=0.5", "--out", str(tmp_path)]
    assert main(common + ["--map-source", "perturbed"]) == 2
    assert "strength above 0" in capsys.readouterr().err
    assert main(common + ["--map-source", "gt", "--strength", "1"]) == 2
    assert "go with --map-source perturbed" in capsys.readouterr().err
    assert main(common + ["--map-source", "perturbed", "--perturbation", "dropout", "--strength", "1"]) == 0
    assert list(json.loads((tmp_path / "metrics.json").read_text())["closed_loop"]) == ["dropout@1"]


def test_the_planner_brakes_no_harder_than_the_action_allows():
    """A rollout that brakes harder than ``ContinuousAction`` can looks safe and is not."""
    from sim.closedloop.planner import PlannerConfig

    env = MapClosedLoopEnv(ClosedLoopConfig(map_source="gt", **SHORT))
    assert PlannerConfig().max_decel <= -env.action_space.low[0]


def test_the_ego_brakes_at_the_asked_rate_and_harder_than_traffic_can():
    """A leader braking at highway-env's IDM limit (6 m/s^2) left an ego held to 5 m/s^2 unable
    to stop behind it (episode 7500136). Full braking asks for -8 m/s^2 and gets it."""
    from highway_env.vehicle.behavior import IDMVehicle

    env = MapClosedLoopEnv(ClosedLoopConfig(map_source="gt", **SHORT))
    observation, _ = env.reset(seed=3)
    assert -env.action_space.low[0] > IDMVehicle.ACC_MAX
    speeds = [observation["ego"][0]]
    for _ in range(3):
        observation, *_ = env.step(np.array([env.action_space.low[0], 0.0]))
        speeds.append(observation["ego"][0])
    assert np.diff(speeds) == pytest.approx(env.action_space.low[0] / env.config.hz, rel=0.05)


def test_procedural_traffic_sees_the_car_behind_on_the_previous_lane_segment():
    """A generated road is many short lane segments. MOBIL lets a vehicle change lanes only if
    the car behind in the target lane would not have to brake hard; that car must be found on
    the segment before the vehicle's own too. Episode seed 737407: a car stalled just past the
    start of a curve turned into the ego's lane 3 m ahead of it, closing at 7.7 m/s, because
    the ego, still on the straight before the curve, was not seen."""
    from highway_env.vehicle.behavior import IDMVehicle
    from highway_env.vehicle.kinematics import Vehicle

    from sim.closedloop.scenes import make_highway

    highway, _ = make_highway("proc_road", ClosedLoopConfig(**PROCEDURAL), 737407)
    road = highway.unwrapped.road
    straight, curve = road.network.get_lane(("f0", "f1", 1)), road.network.get_lane(("f1", "f2", 0))
    ego = Vehicle(road, straight.position(straight.length - 6.5, 0.0), straight.heading_at(straight.length), 10.0)
    slow = IDMVehicle(road, curve.position(2.5, 0.0), curve.heading_at(2.5), 2.2, target_speed=9.0)
    ahead = IDMVehicle(road, curve.position(12.0, 0.0), curve.heading_at(12.0), 2.0)   # why it would change lanes
    road.vehicles = [ego, slow, ahead]
    for vehicle in (slow, ahead):
        vehicle.lane_index = road.network.get_closest_lane_index(vehicle.position, vehicle.heading)
    target = ("f1", "f2", 1)
    assert road.neighbour_vehicles(slow, target) == (None, ego)
    assert not slow.mobil(target)
    highway.close()


def test_merge_traffic_sees_the_ego_still_on_the_segment_before_the_ramp_joins():
    """merge-v0's ramp lane runs beside the main road from 230 m, where the main lanes' segment
    ends too. A ramp car there looking to merge must find the ego 18 m behind it on the main
    road's previous segment, or MOBIL lets it cut in with the ego closing at 10 m/s (24 of 125
    merge episodes of fresh seeds 4100000 + 500 ended on the ego running into such a car)."""
    from highway_env.vehicle.behavior import IDMVehicle
    from highway_env.vehicle.kinematics import Vehicle

    from sim.closedloop.scenes import make_highway

    highway, _ = make_highway("merge", ClosedLoopConfig(scenarios=("merge",), duration_s=3.0), 4100013)
    road = highway.unwrapped.road
    main, ramp = road.network.get_lane(("a", "b", 1)), road.network.get_lane(("b", "c", 2))
    # Episode 4100013 at 6.3 s, the step before the cut-in: highway-env's own search finds a
    # vehicle up to a car length before a segment's start, not 12 m.
    ego = Vehicle(road, main.position(main.length - 12.3, 0.0), 0.0, 28.0)
    merging = IDMVehicle(road, ramp.position(5.5, 0.0), 0.0, 18.6)
    ahead = IDMVehicle(road, ramp.position(20.0, 0.0), 0.0, 10.0)   # why it would change lanes
    road.vehicles = [ego, merging, ahead]
    merging.lane_index = ("b", "c", 2)
    assert all(thing.road is road for thing in road.vehicles + road.objects)
    assert road.neighbour_vehicles(merging, ("b", "c", 1)) == (None, ego)
    assert not merging.mobil(("b", "c", 1))
    highway.close()


def test_procedural_traffic_joins_lane_segments_end_to_end_not_by_lane_index():
    """The segments searched for neighbours are those joined end to end: a lane that ends at a
    lane drop has none ahead (highway-env's own option took the leftmost lane of the next segment
    for it; episode seed 7: a car on the dropped lane braked from 16 to 9 m/s behind a car 15 m to
    its left, then had to merge in front of the ego), and an on-ramp continues only into the lane it
    becomes."""
    from highway_env.vehicle.behavior import IDMVehicle

    from sim.closedloop.scenes import make_highway

    highway, _ = make_highway("proc_road", ClosedLoopConfig(**PROCEDURAL), 7)
    road = highway.unwrapped.road
    dropped, leftmost = road.network.get_lane(("f1", "f2", 4)), road.network.get_lane(("f2", "f3", 0))
    assert len(road.network.graph["f2"]["f3"]) == 4   # lane 4 ends at f2
    behind = IDMVehicle(road, dropped.position(dropped.length - 8.0, 0.0), dropped.heading_at(dropped.length), 15.0)
    far_left = IDMVehicle(road, leftmost.position(3.0, 0.0), leftmost.heading_at(3.0), 9.0)
    road.vehicles = [behind, far_left]
    for vehicle in road.vehicles:
        vehicle.lane_index = road.network.get_closest_lane_index(vehicle.position, vehicle.heading)
    assert behind.lane_index == ("f1", "f2", 4) and road.neighbour_vehicles(behind) == (None, None)
    ramp = road.network.get_lane(("r4", "f4", 0))
    (after, offset), = [(lane, offset) for lane, offset in road.connected_lanes(("r4", "f4", 0)) if offset > 0]
    assert np.linalg.norm(after.position(0.0, 0.0) - ramp.position(ramp.length, 0.0)) < 0.5
    for index in [("f4", "f5", i) for i in range(len(road.network.graph["f4"]["f5"]))]:
        behind_it = [lane for lane, offset in road.connected_lanes(index) if offset < 0]
        assert len(behind_it) == 1 and (behind_it[0] is ramp) == (road.network.get_lane(index) is after)
    highway.close()


@pytest.mark.parametrize("speed, ahead, lateral, steps_out", [
    (17.4, 32.0, 3.3, False),   # episode 5300011: 30 m to stop at 5 m/s^2, let alone 3
    (17.4, 70.0, 3.3, True),    # 0.5 s x 17.4 + 17.4^2 / 6 = 59 m
    (0.0, 2.0, 3.0, True),      # a stopped ego: walkers cross in front of it
    (17.4, -4.0, 3.0, True),    # behind the ego's front
    (17.4, 32.0, 25.0, True),   # a crossing on another road
])
def test_a_walker_steps_out_only_where_the_ego_could_stop_for_it(speed, ahead, lateral, steps_out):
    from types import SimpleNamespace

    from sim.closedloop.scenes import ego_could_stop_for

    ego = SimpleNamespace(position=np.array([10.0, 5.0]), heading=np.pi / 2, speed=speed, LENGTH=5.0)
    start = ego.position + np.array([-lateral, ahead + ego.LENGTH / 2])   # heading +y: ahead is +y
    assert ego_could_stop_for(ego, start) == steps_out


def test_closed_loop_traffic_never_drives_backwards():
    """IDM brakes behind an obstacle harder than a stop needs, and highway-env lets speeds fall
    to -40 m/s: a car stopped for walkers reversed at 2.4 m/s into the ego's lane (episode
    6400135). On the closed loop's roads a vehicle stops instead."""
    from highway_env.vehicle.behavior import IDMVehicle
    from highway_env.vehicle.objects import Obstacle

    from sim.closedloop.scenes import make_highway

    highway, _ = make_highway("merge", ClosedLoopConfig(scenarios=("merge",), duration_s=3.0), 0)
    road = highway.unwrapped.road
    lane = road.network.get_lane(("a", "b", 0))
    car = IDMVehicle(road, lane.position(50.0, 0.0), 0.0, 3.0)
    road.vehicles, road.objects = [car], [Obstacle(road, lane.position(56.0, 0.0))]   # 1 m bumper gap
    car.lane_index = ("a", "b", 0)
    speeds = []
    for _ in range(20):
        road.act()
        road.step(0.1)
        speeds.append(car.speed)
    assert min(speeds) == 0.0 and speeds[-1] == 0.0
    highway.close()
