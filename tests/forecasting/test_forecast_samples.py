import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from forecast_helpers import frame_with, straight_track, times
from forecasting.map_sources import GroundTruthMap, NoMap
from forecasting.samples import ForecastDataConfig, extract_samples, extract_training_samples, states_at
from forecasting.transforms import apply, invert, se2, se2_from_pose, transform_map

coords = st.floats(-1e3, 1e3, allow_nan=False)
angles = st.floats(-10.0, 10.0, allow_nan=False)


@given(coords, coords, angles, st.lists(st.tuples(coords, coords), min_size=1, max_size=20))
def test_agent_frame_round_trip(x, y, yaw, points):
    points = np.array(points)
    world_from_agent = se2(x, y, yaw)
    local = apply(invert(world_from_agent), points)
    np.testing.assert_allclose(apply(world_from_agent, local), points, atol=1e-7)
    np.testing.assert_allclose(invert(invert(world_from_agent)), world_from_agent, atol=1e-12)


def test_agent_frame_by_hand():
    # An agent at (10, 5) heading north (+y): a point 2 m north of it is 2 m ahead (x = 2).
    agent_from_world = invert(se2(10.0, 5.0, np.pi / 2))
    np.testing.assert_allclose(apply(agent_from_world, [[10.0, 7.0], [9.0, 5.0]]), [[2.0, 0.0], [0.0, 1.0]],
                               atol=1e-12)


def test_sample_is_agent_centred_and_heading_aligned():
    heading = 0.3
    agent = straight_track("a", 5.0, 2.0, heading, 10.0, times())
    frame = frame_with([straight_track("ego", 0, 0, 0, 0, times(), "ego"), agent], now=1.0)
    [sample] = extract_samples([frame], NoMap())
    assert sample.track_id == "a" and sample.map is None
    np.testing.assert_allclose(sample.history[-1], [0.0, 0.0, 0.0], atol=1e-9)
    # Straight along its heading: the whole track lies on the agent's x axis.
    np.testing.assert_allclose(sample.future[:, 1], 0.0, atol=1e-9)
    np.testing.assert_allclose(sample.future[:, 0], 10.0 * 0.1 * np.arange(1, 31), atol=1e-9)
    np.testing.assert_allclose(sample.history[:, 0], -10.0 * 0.1 * np.arange(10, -1, -1), atol=1e-9)
    np.testing.assert_allclose(sample.future_timestamps, 1.0 + 0.1 * np.arange(1, 31))
    # Back to the world: the future is the track's own positions.
    world = apply(sample.world_from_agent, sample.future)
    np.testing.assert_allclose(world[-1], [agent.x[40], agent.y[40]], atol=1e-9)


def test_map_in_agent_frame_equals_transformed_ego_map():
    ego_xy, ego_yaw = (100.0, -20.0), 0.7
    ego = straight_track("ego", *ego_xy, ego_yaw, 5.0, times(), "ego")
    world_from_ego = se2(*ego_xy, ego_yaw)
    start = apply(world_from_ego, [[8.0, 3.0]])[0]
    agent = straight_track("a", start[0] - 8 * np.cos(1.0), start[1] - 8 * np.sin(1.0), 1.0, 8.0, times())
    frame = frame_with([ego, agent], now=1.0, ego_xy=ego_xy, ego_yaw=ego_yaw)
    [sample] = extract_samples([frame], GroundTruthMap())
    agent_from_world = invert(sample.world_from_agent)
    for got, ego_element in zip(sample.map.elements, frame.gt_map.elements):
        # Each vertex: ego frame -> world (by the ego pose) -> agent frame, one point at a time.
        expected = [apply(agent_from_world, apply(se2_from_pose(frame.ego_pose), p[None]))[0]
                    for p in ego_element.points]
        np.testing.assert_allclose(got.points, expected, atol=1e-9)
        assert got.label == ego_element.label and got.score == ego_element.score
    assert len(sample.map.elements) == len(frame.gt_map.elements)
    again = transform_map(sample.map, invert(agent_from_world @ se2_from_pose(frame.ego_pose)))
    for back, original in zip(again.elements, frame.gt_map.elements):
        np.testing.assert_allclose(back.points, original.points, atol=1e-9)


def test_which_agents_give_samples():
    t = times()
    agents = [
        straight_track("ego", 0, 0, 0, 10.0, t, "ego"),
        straight_track("inside", 0, 3, 0, 10.0, t),
        straight_track("outside", 0, 40, 0, 10.0, t),                      # y = 40 m: outside the window
        straight_track("short-future", 0, -3, 0, 10.0, times(0.0, 3.0)),   # track ends before 3 s of future
        straight_track("gap-in-future", 0, 6, 0, 10.0, t, valid=np.arange(len(t)) != 25),
        straight_track("one-history-step", 0, -6, 0, 10.0, times(1.0, 4.0)),
        straight_track("pedestrian", 5, 5, 1.0, 1.2, t, "pedestrian"),
    ]
    samples = extract_samples([frame_with(agents, now=1.0)], NoMap())
    assert sorted(s.track_id for s in samples) == ["inside", "pedestrian"]
    relaxed = extract_samples([frame_with(agents, now=1.0)], NoMap(), ForecastDataConfig(min_history_steps=1))
    assert "one-history-step" in {s.track_id for s in relaxed}


def test_history_mask_and_neighbours():
    t = times()
    valid = np.ones(len(t), bool)
    valid[3:6] = False  # a gap in the history
    agents = [straight_track("ego", 0, 0, 0, 10.0, t, "ego"),
              straight_track("a", 0, 3, 0, 10.0, t, valid=valid),
              straight_track("near", 5, 3, 0, 10.0, t),
              straight_track("far", -29, -14, 0, 10.0, t)]
    config = ForecastDataConfig(neighbor_radius=20.0)
    samples = {s.track_id: s for s in extract_samples([frame_with(agents, now=1.0)], NoMap(), config)}
    a = samples["a"]
    np.testing.assert_array_equal(a.history_valid, ~np.isin(np.arange(11), [3, 4, 5]))
    assert np.all(a.history[~a.history_valid] == 0)
    # Neighbours within 20 m, nearest first: "near" (5 m) then the ego (3 m lateral, 0 ahead -> 3 m).
    assert a.neighbors.shape == (2, 11, 3)
    np.testing.assert_allclose(a.neighbors[0, -1, :2], [0.0, -3.0], atol=1e-9)   # the ego, 3 m to the right
    np.testing.assert_allclose(a.neighbors[1, -1, :2], [5.0, 0.0], atol=1e-9)
    capped = extract_samples([frame_with(agents, now=1.0)], NoMap(), ForecastDataConfig(max_neighbors=1))
    assert all(len(s.neighbors) <= 1 for s in capped)


def test_times_matched_by_timestamp_not_index():
    # The track starts at -0.5 s: index 10 is not "now", the timestamp 1.0 s is.
    t = times(-0.5, 4.0)
    agent = straight_track("a", 0, 3, 0, 10.0, t)
    states, valid = states_at(agent, np.array([1.0, 1.04, 10.0]), 0.05)
    np.testing.assert_array_equal(valid, [True, True, False])
    np.testing.assert_allclose(states[0, 0], 10.0, atol=1e-9)


def test_bad_config_is_refused():
    with pytest.raises(ValueError, match="min_history_steps"):
        ForecastDataConfig(min_history_steps=20)


def test_training_offsets_cut_earlier_samples_with_the_frame_map():
    t = times()   # 0 .. 4 s; the frame is at 1.0 s, so 1 s of history and 3 s of future just fit
    agents = [straight_track("ego", 0, 0, 0, 10.0, t, "ego"), straight_track("a", 0, 3, 0, 10.0, times(-1.0, 4.0))]
    frame = frame_with(agents, now=1.0)
    config = ForecastDataConfig(train_offsets_steps=(0, 2))
    # Validation and test: the frame time only, whatever the option says.
    np.testing.assert_allclose([s.future_timestamps[0] for s in extract_samples([frame], GroundTruthMap(), config)],
                               [1.1])
    samples = extract_training_samples([frame], GroundTruthMap(), config)
    np.testing.assert_allclose([s.future_timestamps[0] for s in samples], [1.1, 0.9])
    early = samples[1]
    assert early.frame_id == frame.frame_id
    # Cut at 0.8 s the agent stands 2 m further back: the frame's (static) map moves with it.
    np.testing.assert_allclose(early.world_from_agent[:2, 2], [8.0, 3.0], atol=1e-9)
    np.testing.assert_allclose(early.map.elements[0].points, samples[0].map.elements[0].points + [2.0, 0.0],
                               atol=1e-9)
    # The future ends at 3.8 s, still inside the track (which ends at 4 s).
    np.testing.assert_allclose(early.future[-1], [30.0, 0.0], atol=1e-9)


@pytest.mark.parametrize("offsets", [(), (0, 0), (-1,), (1.5,)])
def test_bad_training_offsets_are_refused(offsets):
    with pytest.raises(ValueError, match="train_offsets_steps"):
        ForecastDataConfig(train_offsets_steps=offsets)


@pytest.mark.parametrize("source", ["none", "gt", "perturbed"])
def test_swapping_maps_equals_cutting_the_samples_again(synthetic_frames, source):
    from forecasting.map_sources import build_map_source
    from forecasting.samples import with_maps

    frames = synthetic_frames["train"][:10]
    map_source = build_map_source(source, perturbation="vertex_jitter", strength=1.0, seed=3)
    expected = extract_samples(frames, map_source)
    swapped = with_maps(extract_samples(frames, NoMap()), frames, map_source)
    assert [(s.frame_id, s.track_id) for s in swapped] == [(s.frame_id, s.track_id) for s in expected]
    for a, b in zip(swapped, expected):
        np.testing.assert_array_equal(a.history, b.history)
        np.testing.assert_array_equal(a.neighbors, b.neighbors)
        assert (a.map is None) == (b.map is None) == (source == "none")
        if a.map is not None:
            assert [e.label for e in a.map.elements] == [e.label for e in b.map.elements]
            for ea, eb in zip(a.map.elements, b.map.elements):
                np.testing.assert_array_equal(ea.points, eb.points)


def test_a_moved_map_keeps_labels_and_scores_and_a_non_finite_move_is_refused():
    from vmn.types import MapElement, VectorMap

    element = MapElement("divider", [[0.0, 0.0], [1.0, 0.0], [2.0, 1.0]], 0.4, [0.1, 0.2, 0.3])
    moved = transform_map(VectorMap("f", [element]), se2(1.0, 2.0, np.pi / 2)).elements[0]
    np.testing.assert_allclose(moved.points, [[1.0, 2.0], [1.0, 3.0], [0.0, 4.0]], atol=1e-12)
    assert (moved.label, moved.score, list(moved.point_scores)) == ("divider", 0.4, [0.1, 0.2, 0.3])
    assert element.points[1].tolist() == [1.0, 0.0]   # the source element is left as it was
    with pytest.raises(ValueError, match="non-finite"):
        transform_map(VectorMap("f", [element]), se2(np.nan, 0.0, 0.0))
    with pytest.raises(ValueError, match="shape"):
        element.with_points(np.zeros((2, 2)))
