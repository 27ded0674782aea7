"""Lane centres derived from a map's own dividers and boundaries.

A map of the ``paper`` class protocol has no ``centerline`` elements, yet the lanes are
there: two neighbouring lines a lane width apart bound one, and its centre runs midway
between them. ``derive_lane_centres`` finds every such lane in the map, not only the ones at
the ego: from stations every ``station_spacing`` metres along each line it casts a ray to
either side and takes the first other line the ray meets. Where that line lies a lane width
away and runs roughly parallel, the midpoint is a point of a lane centre. Each lane is found
from both of its lines; the one that sees more of it draws it, as one polyline per unbroken
run of stations, in that line's direction.

With ``connect_ends`` the centres also run on through junctions, whose connecting lanes no
line bounds: ``vmn.lane_connectors`` joins the ends that face each other across such a gap.

The centres use nothing but the map's lines, so a forecaster that reads them still consumes
only what the mapper drew; a map's lines that are wrong give wrong lanes.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vmn.lane_connectors import ConnectorConfig, connect_lane_ends
from vmn.types import MapElement, VectorMap

LINE_CLASSES = ("divider", "boundary")


@dataclass(frozen=True)
class LaneConfig:
    min_width: float = 2.5          # m between two lines that bound one lane
    max_width: float = 6.0          # m; highway-env's racetrack lanes are 5 m wide
    station_spacing: float = 2.0    # m between the cross-sections along a line
    min_parallel_cos: float = 0.9   # the two lines may meet at up to ~25 degrees
    min_length: float = 4.0         # m: a shorter run of centre points is dropped
    connect_ends: bool = False      # also join the centres' ends across junctions
    connectors: ConnectorConfig = ConnectorConfig()


def derive_lane_centres(vector_map: VectorMap, config: LaneConfig = LaneConfig()) -> list[MapElement]:
    """``centerline`` elements between the map's dividers and boundaries (see the module
    docstring); each scores as the less confident of its two lines."""
    centres = _centres_between_lines(vector_map, config)
    if not config.connect_ends:
        return centres
    lines = [e for e in vector_map.elements if e.label in LINE_CLASSES]
    return centres + connect_lane_ends(centres, lines, config.connectors)


def _centres_between_lines(vector_map: VectorMap, config: LaneConfig) -> list[MapElement]:
    lines = [e for e in vector_map.elements if e.label in LINE_CLASSES]
    if len(lines) < 2:
        return []
    seg_start, seg_end, seg_line = _segments(lines)                                  # [K, 2], [K, 2], [K]
    points, tangents, owner, index = _stations(lines, config.station_spacing)        # [S, 2], [S, 2], [S], [S]
    normals = np.stack([-tangents[:, 1], tangents[:, 0]], axis=1)                    # [S, 2] to the left
    found = []                                   # per side: the stations that see a lane
    for side_rank, side in enumerate((1.0, -1.0)):
        distance, hit_line = _first_hit(points, side * normals, owner, seg_start, seg_end, seg_line, tangents,
                                        config)                                       # [S], [S]
        lane = np.isfinite(distance) & (distance >= config.min_width)
        centres = points + side * normals * (np.where(lane, distance, 0.0)[:, None] / 2)   # [S, 2]
        s = np.flatnonzero(lane)
        found.append((np.minimum(owner[s], hit_line[s]), np.maximum(owner[s], hit_line[s]), owner[s], index[s],
                      np.full(len(s), side_rank), centres[s]))
    first, second, drawn, station, side_rank, centre = (np.concatenate(column) for column in zip(*found))
    if len(first) == 0:
        return []
    # By lane (its pair of lines), then the line that sees it, then station, then side.
    order = np.lexsort((side_rank, station, drawn, second, first))
    first, second, drawn, station, centre = first[order], second[order], drawn[order], station[order], centre[order]
    pair_starts = np.flatnonzero(np.r_[True, (first[1:] != first[:-1]) | (second[1:] != second[:-1])])
    elements = []
    for begin, end in zip(pair_starts, np.r_[pair_starts[1:], len(first)]):
        a, b = first[begin], second[begin]
        _, start_of, count = np.unique(drawn[begin:end], return_index=True, return_counts=True)
        best = int(np.argmax(count))                    # the line that sees most of it; the lower index on a tie
        run_start = begin + start_of[best]
        stations, points_seen = station[run_start:run_start + count[best]], centre[run_start:run_start + count[best]]
        score = min(lines[a].score, lines[b].score)
        breaks = np.flatnonzero(np.diff(stations) != 1) + 1         # a skipped station breaks a run
        for run in np.split(points_seen, breaks):
            if len(run) >= 2 and np.linalg.norm(np.diff(run, axis=0), axis=1).sum() >= config.min_length:
                elements.append(MapElement("centerline", np.array(run), score))
    return elements


def with_lane_centres(vector_map: VectorMap | None, config: LaneConfig = LaneConfig()) -> VectorMap | None:
    """``vector_map`` with its derived lane centres added after its own elements."""
    if vector_map is None:
        return None
    return VectorMap(vector_map.frame_id, vector_map.elements + derive_lane_centres(vector_map, config),
                     vector_map.window)


def _segments(lines: list[MapElement]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every segment of every line: start [K, 2], end [K, 2], line index [K]."""
    starts = np.concatenate([line.points[:-1] for line in lines])
    ends = np.concatenate([line.points[1:] for line in lines])
    owner = np.concatenate([np.full(len(line.points) - 1, i) for i, line in enumerate(lines)])
    return starts, ends, owner


def _stations(lines: list[MapElement], spacing: float):
    """Points every ``spacing`` m along each line (its end included), with the unit tangent of
    the segment each lies on, the line's index and the station's index along its line."""
    points, tangents, owners, indices = [], [], [], []
    for i, line in enumerate(lines):
        step = np.diff(line.points, axis=0)                                          # [N-1, 2]
        length = np.linalg.norm(step, axis=1)                                        # [N-1]
        keep = length > 1e-9
        step, length, begin = step[keep], length[keep], line.points[:-1][keep]
        if len(length) == 0:
            continue
        arc = np.concatenate([[0.0], np.cumsum(length)])                             # [M+1]
        stations = np.append(np.arange(0.0, arc[-1], spacing), arc[-1])              # [T]
        segment = np.clip(np.searchsorted(arc, stations, side="right") - 1, 0, len(length) - 1)
        along = (stations - arc[segment]) / length[segment]
        points.append(begin[segment] + along[:, None] * step[segment])
        tangents.append(step[segment] / length[segment, None])
        owners.append(np.full(len(stations), i))
        indices.append(np.arange(len(stations)))
    return (np.concatenate(points), np.concatenate(tangents), np.concatenate(owners),
            np.concatenate(indices))


def _first_hit(points, directions, owner, seg_start, seg_end, seg_line, tangents, config: LaneConfig):
    """Per station, the distance along ``directions`` to the first segment of another line
    within ``config.max_width`` (inf where none, or where that line is not roughly parallel)
    and that line's index."""
    edge = seg_end - seg_start                                                       # [K, 2]
    offset = seg_start[None, :, :] - points[:, None, :]                              # [S, K, 2]
    denom = directions[:, None, 0] * edge[None, :, 1] - directions[:, None, 1] * edge[None, :, 0]   # [S, K]
    safe = np.where(np.abs(denom) > 1e-12, denom, np.inf)
    t = (offset[..., 0] * edge[None, :, 1] - offset[..., 1] * edge[None, :, 0]) / safe              # [S, K]
    u = (offset[..., 0] * directions[:, None, 1] - offset[..., 1] * directions[:, None, 0]) / safe  # [S, K]
    valid = (t > 1e-6) & (t <= config.max_width) & (u >= 0.0) & (u <= 1.0) & (seg_line[None, :] != owner[:, None])
    t = np.where(valid, t, np.inf)
    nearest = np.argmin(t, axis=1)                                                   # [S]
    distance = t[np.arange(len(points)), nearest]                                    # [S]
    unit_edge = edge[nearest] / np.maximum(np.linalg.norm(edge[nearest], axis=1, keepdims=True), 1e-12)
    parallel = np.abs((unit_edge * tangents).sum(axis=1)) >= config.min_parallel_cos
    return np.where(parallel, distance, np.inf), seg_line[nearest]
