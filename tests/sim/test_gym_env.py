"""The closed loop as a gymnasium environment: registered by `import sim`, with its real observation space."""
import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from sim.closedloop.env import ClosedLoopConfig, MapClosedLoopEnv

# Short episodes: every reset also drives an IDM reference over the whole episode.
SHORT = dict(scenarios=("highway",), duration_s=0.5, vehicles_count=4, lanes=2)


@pytest.mark.slow
def test_import_sim_registers_the_environment_without_loading_it():
    code = ("import sys, gymnasium, sim; assert 'sim.closedloop.env' not in sys.modules; "
            "env = gymnasium.make('vmnbench/MapClosedLoop-v0'); print(type(env.unwrapped).__name__)")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "MapClosedLoopEnv"


@pytest.mark.slow
@pytest.mark.parametrize("source", ["gt", "none", "perturbed"])
def test_every_observation_lies_in_the_declared_space(source):
    config = ClosedLoopConfig(map_source=source, perturbation="dropout", strength=0.5, **SHORT)
    # gymnasium.make's passive checker warns about an observation outside its space.
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        env = gym.make("vmnbench/MapClosedLoop-v0", config=config)
        observation, _ = env.reset(seed=2)
    assert set(env.observation_space) == {"ego", "map", "forecasts", "tracks", "ego_pose"}
    seen_tracks = False
    for _ in range(3):
        assert observation in env.observation_space
        observation, *_ = env.step(np.zeros(2))
        seen_tracks |= bool(observation["tracks"])
    assert seen_tracks and observation["forecasts"]   # the spaces were tested on agents too
    assert (observation["map"] is None) == (source == "none")
    assert not env.observation_space.contains({**observation, "map": None if source != "none" else observation})
    assert not env.observation_space.contains({**observation, "tracks": ["veh-0"]})


@pytest.mark.slow
def test_a_seed_gives_the_same_track_ids():
    ids = []
    for _ in range(2):
        env = MapClosedLoopEnv(ClosedLoopConfig(**SHORT))
        env.reset(seed=4)
        observation, *_ = env.step(np.zeros(2))
        ids.append(([t.track_id for t in observation["tracks"]], list(observation["forecasts"])))
    assert ids[0] == ids[1] and ids[0][0]


@pytest.mark.slow
def test_the_environment_passes_gymnasiums_check_env():
    env = gym.make("vmnbench/MapClosedLoop-v0", config=ClosedLoopConfig(**SHORT))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    # The one recommendation left: the action is physical (m/s^2, rad), not normalized to [-1, 1].
    messages = [str(w.message) for w in caught]
    assert all("normalized space" in m for m in messages), messages
