import numpy as np
import pytest
from hypothesis import example, given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from vmn.geometry import (
    clip_polyline,
    cut_polyline,
    keypoints,
    polyline_length,
    resample_polyline,
    resample_polylines,
    sample_by_curvature,
    sample_fixed_interval,
    simplify_rdp,
)
from vmn.tokens import EOS, Grid
from vmn.types import Window

coordinate = st.floats(-50, 50, allow_nan=False, allow_infinity=False)
polylines = st.integers(2, 12).flatmap(lambda n: arrays(np.float64, (n, 2), elements=coordinate))


@given(polylines, st.integers(2, 150))
def test_resampling_preserves_endpoints_and_length(points, n):
    out = resample_polyline(points, n)
    assert out.shape == (n, 2)
    np.testing.assert_array_equal(out[0], points[0])
    np.testing.assert_array_equal(out[-1], points[-1])
    # Evenly spaced samples lie on the polyline, so the resampled length cannot exceed it,
    # and with many samples it approaches it.
    assert polyline_length(out) <= polyline_length(points) + 1e-7


@given(polylines, st.floats(0.5, 80))
def test_cut_pieces_are_short_equal_chained_and_as_few_as_can_be(points, max_length):
    pieces = cut_polyline(points, max_length)
    lengths = np.array([polyline_length(piece) for piece in pieces])
    total = polyline_length(points)
    assert len(pieces) == max(int(np.ceil(total / max_length - 1e-9)), 1)
    assert np.all(lengths <= max_length + 1e-7)
    np.testing.assert_allclose(lengths.sum(), total, rtol=1e-9, atol=1e-7)   # on the line, nothing left out
    np.testing.assert_allclose(lengths, total / len(pieces), atol=1e-7)       # equal shares
    np.testing.assert_array_equal(pieces[0][0], points[0])
    np.testing.assert_allclose(pieces[-1][-1], points[-1], atol=1e-9)
    for piece, following in zip(pieces, pieces[1:]):
        np.testing.assert_array_equal(piece[-1], following[0])


def test_cut_by_hand_with_a_value_column():
    # An L of 10 + 5 m with a confidence per vertex, cut into pieces of at most 6 m: 3 of 5 m.
    vertices = np.array([[0.0, 0.0, 1.0], [10.0, 0.0, 0.0], [10.0, 5.0, 0.5]])
    pieces = cut_polyline(vertices, 6.0)
    np.testing.assert_allclose(pieces[0], [[0, 0, 1.0], [5, 0, 0.5]])
    np.testing.assert_allclose(pieces[1], [[5, 0, 0.5], [10, 0, 0.0]])   # the corner is a cut, not a vertex inside
    np.testing.assert_allclose(pieces[2], [[10, 0, 0.0], [10, 5, 0.5]])
    assert len(cut_polyline(vertices, 15.0)) == 1 and len(cut_polyline(vertices[[0, 0]], 1.0)) == 1
    with pytest.raises(ValueError, match="max_length"):
        cut_polyline(vertices, 0.0)


def test_resampling_is_even_by_arc_length():
    points = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 5.0]])
    out = resample_polyline(points, 4)
    np.testing.assert_allclose(out, [[0, 0], [5, 0], [10, 0], [10, 5]])
    steps = np.linalg.norm(np.diff(resample_polyline(points, 31), axis=0), axis=1)
    np.testing.assert_allclose(steps[[0, 1, 2, -1]], 0.5)


@given(st.lists(polylines, min_size=1, max_size=5), st.integers(2, 50))
def test_batched_resampling_equals_one_at_a_time(lines, n):
    batch = resample_polylines(lines, n)
    for line, row in zip(lines, batch):
        np.testing.assert_allclose(row, resample_polyline(line, n), atol=1e-9)
        assert np.isclose(polyline_length(row), polyline_length(resample_polyline(line, n)))


def test_resampling_with_many_points_keeps_length():
    theta = np.linspace(0, np.pi, 50)
    arc = np.stack([10 * np.cos(theta), 10 * np.sin(theta)], axis=1)
    assert polyline_length(resample_polyline(arc, 2000)) == pytest.approx(polyline_length(arc), rel=1e-4)


def test_simplification_keeps_corners_and_closure():
    line = np.array([[0, 0], [1, 0.01], [2, -0.01], [3, 0], [3, 3]], dtype=float)
    np.testing.assert_array_equal(simplify_rdp(line, 0.1), [[0, 0], [3, 0], [3, 3]])
    ring = np.array([[0, 0], [2, 0], [4, 0], [4, 4], [0, 4], [0, 0]], dtype=float)
    simplified = simplify_rdp(ring, 0.1)
    assert len(simplified) == 5 and np.array_equal(simplified[0], simplified[-1])


def test_curvature_and_fixed_interval_sampling():
    l_shape = np.array([[0, 0], [10, 0], [10, 10]], dtype=float)
    np.testing.assert_allclose(sample_by_curvature(l_shape), l_shape)
    straight = np.array([[0, 0], [2.5, 0]], dtype=float)
    np.testing.assert_allclose(sample_fixed_interval(straight, 1.0), [[0, 0], [1, 0], [2, 0], [2.5, 0]])
    theta = np.linspace(0, np.pi / 2, 200)
    arc = np.stack([20 * np.cos(theta), 20 * np.sin(theta)], axis=1)
    sparse = sample_by_curvature(arc, angle_threshold_deg=10)
    assert 8 <= len(sparse) <= 12  # a 90 degree turn in ~10 degree steps


def test_clipping_splits_a_line_that_leaves_and_reenters():
    window = Window(-30, 30, -15, 15)
    line = np.array([[-40, 0], [-20, 0], [-20, 20], [0, 20], [0, 0], [40, 0]], dtype=float)
    pieces = clip_polyline(line, window)
    assert len(pieces) == 2
    np.testing.assert_allclose(pieces[0], [[-30, 0], [-20, 0], [-20, 15]])
    np.testing.assert_allclose(pieces[1], [[0, 15], [0, 0], [30, 0]])


def test_clipping_keeps_closed_polylines_closed():
    window = Window(-30, 30, -15, 15)
    inside = np.array([[0, 0], [4, 0], [4, 3], [0, 3], [0, 0]], dtype=float)
    (same,) = clip_polyline(inside, window)
    np.testing.assert_array_equal(same, inside)
    crossing = np.array([[25, 0], [35, 0], [35, 3], [25, 3], [25, 0]], dtype=float)
    (area,) = clip_polyline(crossing, window, closed_as_polygon=True)
    assert np.array_equal(area[0], area[-1])
    assert area[:, 0].max() == 30 and area[:, 0].min() == 25
    # As a line, a ring crossing the border comes back as one open piece through its start.
    (piece,) = clip_polyline(crossing, window)
    assert not np.array_equal(piece[0], piece[-1])
    np.testing.assert_allclose(piece[[0, -1]], [[30, 3], [30, 0]])


@given(polylines)
@example(np.array([[2.4e-76, 0], [0, 0], [0, 0], [1, 11], [0, 0]]))  # a spike GEOS once mis-clipped
def test_clipped_pieces_lie_inside_the_window(points):
    window = Window(-20, 20, -10, 10)
    for piece in clip_polyline(points, window):
        assert window.contains(piece).all()
        assert len(piece) >= 2


def test_keypoints():
    line = np.array([[0, 0], [4, 2], [8, -1]], dtype=float)
    np.testing.assert_array_equal(keypoints(line, "bbox"), [[0, -1], [8, 2]])
    sme = keypoints(np.array([[0, 0], [10, 0]], dtype=float), "sme")
    np.testing.assert_allclose(sme, [[0, 0], [5, 0], [10, 0]])
    np.testing.assert_array_equal(keypoints(line, "extreme"), [[0, 0], [8, -1], [4, 2], [8, -1]])
    with pytest.raises(ValueError, match="unknown keypoint"):
        keypoints(line, "corners")


@given(arrays(np.float64, (8, 2), elements=st.floats(-29.99, 29.99)))
def test_tokens_round_trip_within_half_a_cell(points):
    points[:, 1] /= 2  # y in [-15, 15]
    grid = Grid()
    assert grid.cell == pytest.approx((0.3, 0.3))
    sequence = grid.encode(points)
    assert sequence[-1] == EOS and len(sequence) == 2 * len(points) + 1
    assert sequence[0::2][:-1].min() >= 1 and sequence[0::2][:-1].max() <= 200
    assert sequence[1::2].min() >= 1 and sequence[1::2].max() <= 100
    back = grid.decode(sequence)
    assert np.all(np.abs(back - points) <= 0.15 + 1e-9)


def test_decoding_stops_at_eos_in_an_x_position():
    grid = Grid()
    np.testing.assert_allclose(grid.decode([1, 1, 200, 100, EOS, 7, 7]), [[-29.85, -14.85], [29.85, 14.85]])
    with pytest.raises(ValueError, match="non-finite"):
        grid.quantize(np.array([[np.nan, 0.0]]))
