"""Map AP by range (vmn/range_ap.py): hand-built maps with known near and far answers."""
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vmn.metrics import map_ap
from vmn.range_ap import element_centres, in_band, map_ap_by_range
from vmn.types import MapElement, VectorMap


def line(label, start, end, score=1.0):
    return MapElement(label, [start, end], score)


def test_an_element_is_placed_by_its_shape_not_its_vertices():
    # Three vertices bunched at one end of a 20 m line: their mean is at x = 1, its centre at x = 10.
    bunched = VectorMap("s/0", [MapElement("divider", [[0, 0], [1, 0], [2, 0], [20, 0]])])
    np.testing.assert_allclose(element_centres(bunched), [[10.0, 0.0]], atol=1e-9)
    assert len(in_band(bunched, 0, 15).elements) == 1 and not in_band(bunched, 15, math.inf).elements
    assert element_centres(VectorMap("s/1", [])).shape == (0, 2)


def test_near_hits_and_a_far_miss_by_hand():
    gt = [VectorMap("s/0", [line("divider", [0, 0], [10, 0]), line("boundary", [20, 5], [30, 5])])]
    pred = [VectorMap("s/0", [line("divider", [0, 0.2], [10, 0.2], 0.9),      # 0.2 m off: a hit at every threshold
                              line("boundary", [20, 7], [30, 7], 0.8)])]      # 2 m off: a miss at every threshold
    near, far = map_ap_by_range(pred, gt, ("chamfer", "frechet"))
    assert (near["from_m"], near["to_m"], far["from_m"], far["to_m"]) == (0.0, 15.0, 15.0, None)
    for metric in ("chamfer", "frechet"):
        assert near[metric] == {"mAP": 1.0, "per_class": {"ped_crossing": None, "divider": 1.0, "boundary": None}}
        assert far[metric] == {"mAP": 0.0, "per_class": {"ped_crossing": None, "divider": None, "boundary": 0.0}}
    whole = map_ap(pred, gt, "chamfer")
    assert whole["mAP"] == pytest.approx(0.5)       # the two bands' classes, scored together


def test_a_band_is_refused_unless_from_is_below_to():
    with pytest.raises(ValueError, match="expected 0 <= from < to"):
        map_ap_by_range([], [], bands=((15.0, 15.0),))


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.floats(-30, 30), st.floats(-15, 15), st.floats(0.5, 10), st.floats(0, 6.3)),
                min_size=1, max_size=8), st.floats(1.0, 40.0))
def test_the_bands_split_every_element_once(segments, edge):
    elements = [line("divider", [x, y], [x + length * math.cos(a), y + length * math.sin(a)])
                for x, y, length, a in segments]
    vector_map = VectorMap("s/0", elements)
    near, far = in_band(vector_map, 0.0, edge), in_band(vector_map, edge, math.inf)
    assert len(near.elements) + len(far.elements) == len(elements)
    assert all(np.hypot(*element_centres(near)[i]) < edge for i in range(len(near.elements)))
