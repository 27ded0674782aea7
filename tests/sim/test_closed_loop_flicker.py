"""Coherent against flickering perturbed maps in the closed loop (issue 34), and the episode's map
consistency: golden cases on a fixed world map, then a short episode of each."""
from dataclasses import replace

import numpy as np
import pytest

from forecasting.perturb import perturb
from sim.closedloop.env import ClosedLoopConfig, MapClosedLoopEnv
from sim.closedloop.map_consistency import map_consistency
from sim.closedloop.perturbed_map import perturbed_map
from sim.closedloop.runner import drive_episode, summarize_consistency
from vmn.types import MapElement, VectorMap, Window

WINDOW = Window(-200.0, 200.0, -200.0, 200.0)   # wide: no element leaves the view between the poses
# No segment a whole number of metres long: coherent jitter densifies to 1 m pieces by a ceil, which
# rounding may tip by one piece for such a segment (an extra point on the same line).
WORLD = [MapElement("divider", np.c_[np.linspace(-60.0, 160.3, 23), np.full(23, 1.75)]),
         MapElement("boundary", np.c_[np.linspace(-60.0, 160.3, 12), np.full(12, -5.25)]),
         MapElement("boundary", np.c_[np.linspace(-60.0, 160.3, 45), 5.25 + 0.01 * np.linspace(0.0, 40.0, 45)]),
         MapElement("ped_crossing", np.array([[40.0, -5.0], [44.3, -5.0], [44.3, 5.3], [40.0, 5.3], [40.0, -5.0]]))]
CLASSES = ("ped_crossing", "divider", "boundary")


def _pose(x, y, heading):
    pose = np.eye(4)
    pose[:2, :2] = [[np.cos(heading), -np.sin(heading)], [np.sin(heading), np.cos(heading)]]
    pose[:2, 3] = x, y
    return pose


def _ego_map(pose, frame_id="highway/000000"):
    """The world map as the ego at ``pose`` sees it (ego frame, no cut)."""
    inverse = np.linalg.inv(pose)
    return VectorMap(frame_id, [MapElement(e.label, e.points @ inverse[:2, :2].T + inverse[:2, 3]) for e in WORLD],
                     WINDOW)


def _world(vector_map, pose):
    return [(e.label, e.points @ pose[:2, :2].T + pose[:2, 3]) for e in vector_map.elements]


def _same(a, b):
    return len(a) == len(b) and all(la == lb and pa.shape == pb.shape and np.allclose(pa, pb, atol=1e-9)
                                    for (la, pa), (lb, pb) in zip(a, b))


# The ego drives and turns: updates 0, 1 and 3 (steps 0, 5, 15), and step 7, between updates 1 and 2.
POSES = {0: _pose(0.0, 0.0, 0.0), 5: _pose(12.0, 0.4, 0.05), 7: _pose(17.0, 0.7, 0.08), 15: _pose(37.0, 1.5, 0.1)}
STRENGTHS = {"vertex_jitter": 0.5, "dropout": 0.5, "class_flip": 0.5}


def _config(name, draws):
    return ClosedLoopConfig(map_source="perturbed", perturbation=name, strength=STRENGTHS.get(name, 1.0),
                            perturbation_draws=draws, map_classes=CLASSES, perception_every=5)


@pytest.mark.parametrize("name", ["vertex_jitter", "dropout", "class_flip"])
def test_a_coherent_map_is_the_same_in_the_world_at_every_perception_update(name):
    config = _config(name, "coherent")
    worlds = {step: _world(perturbed_map(_ego_map(pose), config, 11, step, pose), pose) for step, pose in POSES.items()}
    assert all(_same(worlds[0], worlds[step]) for step in POSES)
    assert not _same(worlds[0], [(e.label, e.points) for e in WORLD])   # and still an error
    # Another episode, another error.
    other = _world(perturbed_map(_ego_map(POSES[0]), config, 12, 0, POSES[0]), POSES[0])
    assert not _same(worlds[0], other)


@pytest.mark.parametrize("name", ["vertex_jitter", "dropout", "class_flip"])
def test_a_flickering_map_is_drawn_anew_at_every_update_and_held_in_between(name):
    config = _config(name, "flickering")
    worlds = {step: _world(perturbed_map(_ego_map(pose), config, 11, step, pose), pose) for step, pose in POSES.items()}
    assert _same(worlds[5], worlds[7])                      # one update: the same error in the world
    assert not _same(worlds[0], worlds[5]) and not _same(worlds[5], worlds[15])
    # The same kind of error as the coherent one: coherent is the flickering draw of update 0.
    coherent = _world(perturbed_map(_ego_map(POSES[0]), _config(name, "coherent"), 11, 0, POSES[0]), POSES[0])
    assert not _same(coherent, worlds[15])


def test_lateral_shift_coherent_keeps_its_sign_and_flickering_changes_it():
    def offsets(draws):
        config = _config("lateral_shift", draws)
        pose = POSES[0]
        return [float(perturbed_map(_ego_map(pose), config, 3, 5 * update, pose).elements[0].points[0, 1]
                      - _ego_map(pose).elements[0].points[0, 1]) for update in range(12)]

    coherent, flickering = offsets("coherent"), offsets("flickering")
    assert len(set(coherent)) == 1 and abs(coherent[0]) == pytest.approx(1.0)
    assert set(np.round(flickering, 9)) == {-1.0, 1.0}


@pytest.mark.parametrize("name", ["lateral_shift", "vertex_jitter", "dropout", "class_flip", "truncation"])
def test_the_default_draws_are_perturbs_from_the_episode_seed_at_every_step(name):
    config = replace(_config(name, "episode"), strength=0.5)
    gt = _ego_map(POSES[5])
    expected = perturb(gt, name, 0.5, np.random.default_rng(11))
    for step, pose in POSES.items():
        assert perturbed_map(gt, config, 11, step, pose).elements == expected.elements


def test_a_coherent_lateral_shift_is_the_default_one_draw_for_draw():
    """So a run's own lateral_shift setting is the coherent row of the pair (eval/flicker.py)."""
    for step, pose in POSES.items():
        gt = _ego_map(pose)
        assert (perturbed_map(gt, _config("lateral_shift", "coherent"), 7, step, pose).elements
                == perturbed_map(gt, _config("lateral_shift", "episode"), 7, step, pose).elements)


def test_bad_draws_are_refused():
    with pytest.raises(ValueError, match="perturbation_draws: expected one of"):
        MapClosedLoopEnv(replace(_config("lateral_shift", "coherent"), perturbation_draws="sometimes"))
    with pytest.raises(ValueError, match="no world-tied variant"):
        MapClosedLoopEnv(replace(_config("truncation", "flickering"), strength=0.5))
    MapClosedLoopEnv(replace(_config("truncation", "episode"), strength=0.5))   # as before


def test_map_consistency_of_a_steady_and_a_flickering_sequence():
    steps = (0, 5, 15)
    steady = [(_ego_map(POSES[s]), _ego_map(POSES[s]), POSES[s]) for s in steps]
    result = map_consistency(steady, CLASSES)
    assert result["num_pairs"] == 2
    assert result["persistence"] == 1.0 and result["displacement"] < 1e-6 and result["C-mAP"] == result["mAP"] == 1.0
    assert result["gt_persistence"] == 1.0
    # A +-0.3 m sideways jump every update: every line (along the motion) persists, 0.6 m away.
    lines = ("divider", "boundary")
    shifted = []
    for k, s in enumerate(steps):
        gt = _ego_map(POSES[s])
        offset = np.array([0.0, 0.3 if k % 2 == 0 else -0.3])
        shifted.append((VectorMap(gt.frame_id, [MapElement(e.label, e.points + offset) for e in gt.elements], WINDOW),
                        gt, POSES[s]))
    result = map_consistency(shifted, lines)
    assert result["persistence"] == 1.0 and result["displacement"] == pytest.approx(0.6, abs=1e-3)
    assert map_consistency(steady[:1], CLASSES)["persistence"] is None
    assert summarize_consistency([{"consistency": map_consistency(steady, CLASSES)},
                                  {"consistency": map_consistency(steady[:1], CLASSES)}])["num_pairs"] == 2


SHORT = dict(scenarios=("highway",), duration_s=2.0, vehicles_count=4, lanes=2, perception_every=5)


@pytest.mark.slow
def test_an_episode_records_the_consistency_of_the_maps_the_planner_saw():
    def run(**overrides):
        return drive_episode(MapClosedLoopEnv(ClosedLoopConfig(**{**SHORT, **overrides})), seed=3)

    gt = run(map_source="gt")["consistency"]
    # Updates at steps 0, 5, 10 and 15 of 20: the map after the last step is never planned on.
    assert gt["num_pairs"] == 3 and gt["persistence"] == gt["gt_persistence"] > 0.9
    assert gt["mAP"] == 1.0
    assert run(map_source="none")["consistency"]["persistence"] is None
    perturbed = dict(map_source="perturbed", perturbation="lateral_shift", strength=1.0)
    coherent, flickering = run(**perturbed, perturbation_draws="coherent"), run(**perturbed,
                                                                              perturbation_draws="flickering")
    assert coherent["consistency"]["persistence"] == gt["persistence"]
    # A 2 m jump is beyond the 1 m matching distance: a flipped update's elements do not persist.
    assert flickering["consistency"]["persistence"] < coherent["consistency"]["persistence"]
    default = run(**perturbed)
    for result in (default, coherent):
        result.pop("seconds")
    assert default == coherent
