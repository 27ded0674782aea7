"""Lane connectors: lane centres through the junctions that no line bounds.

``vmn.lanes.derive_lane_centres`` finds a lane where two lines bound it, so its centres stop
where the lines do: at the mouth of a junction, where the kerbs flare and the paint ends. The
lanes go on through the junction, turning or straight, to the mouths of the other roads.
``connect_lane_ends`` joins two ends of derived centres that face each other across such a gap
with a smooth curve: a cubic Bezier leaving each end along its own direction, the shape a
driver's path through the junction takes.

Two ends are joined when each lies ahead of the other (within ``max_end_angle`` of its outward
direction), within ``max_gap``, the path turns by at most ``max_turn`` (no U-turns), and the
curve crosses no line of the map (a kerb, or a divider, which also keeps a lane broken into
pieces along a zigzag line from being joined to every other piece). Each end keeps its
``per_end`` shortest connectors. A centre has no
travel direction of its own (its lines have none), so each end is tried both as where a
connector leaves and where one arrives, and each pair of ends is joined once.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from shapely.geometry import LineString, MultiLineString
from shapely.prepared import prep

from vmn.types import MapElement


@dataclass(frozen=True)
class ConnectorConfig:
    min_gap: float = 1.0           # m: ends closer than this are one lane broken, not a junction
    max_gap: float = 30.0          # m between the two ends a connector joins
    max_end_angle: float = 75.0    # degrees between an end's outward direction and the chord
    max_turn: float = 120.0        # degrees the path turns from leaving one end to entering the other
    point_spacing: float = 2.0     # m between a connector's points, about
    per_end: int = 4               # connectors kept at each end, shortest chord first


def connect_lane_ends(centres: list[MapElement], lines: list[MapElement],
                      config: ConnectorConfig = ConnectorConfig()) -> list[MapElement]:
    """``centerline`` connectors between the ends of ``centres`` that cross none of ``lines``
    (see the module docstring); each scores as the less confident of the two centres it joins."""
    centres = [c for c in centres if len(c.points) >= 2]
    if len(centres) < 2:
        return []
    at, outward, owner = _ends(centres)                                              # [E, 2], [E, 2], [E]
    chord = at[None, :, :] - at[:, None, :]                                          # [E, E, 2] from end i to end j
    gap = np.linalg.norm(chord, axis=2)                                              # [E, E]
    unit = chord / np.maximum(gap, 1e-9)[..., None]                                  # [E, E, 2]
    ahead_of_i = (outward[:, None, :] * unit).sum(axis=2)                            # [E, E] cos at end i
    ahead_of_j = -(outward[None, :, :] * unit).sum(axis=2)                           # [E, E] cos at end j
    turn = -(outward[:, None, :] * outward[None, :, :]).sum(axis=2)                  # [E, E] cos of the turn
    min_cos = np.cos(np.radians(config.max_end_angle))
    candidate = ((owner[:, None] != owner[None, :]) & (gap > config.min_gap) & (gap <= config.max_gap)
                 & (ahead_of_i >= min_cos) & (ahead_of_j >= min_cos)
                 & (turn >= np.cos(np.radians(config.max_turn))))
    candidate &= np.triu(np.ones_like(candidate), k=1)                               # each pair once
    i_index, j_index = np.nonzero(candidate)
    order = np.argsort(gap[i_index, j_index], kind="stable")                         # shortest chord first
    walls = prep(MultiLineString([line.points for line in lines])) if lines else None
    kept = np.zeros(len(at), dtype=int)
    connectors = []
    for i, j in zip(i_index[order], j_index[order]):
        if kept[i] >= config.per_end or kept[j] >= config.per_end:
            continue
        points = _bezier(at[i], outward[i], at[j], outward[j], gap[i, j], config.point_spacing)   # [P, 2]
        if walls is not None and walls.intersects(LineString(points)):
            continue
        kept[i] += 1
        kept[j] += 1
        score = min(centres[owner[i]].score, centres[owner[j]].score)
        connectors.append(MapElement("centerline", points, score))
    return connectors


def _ends(centres: list[MapElement]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Both ends of every centre: position [E, 2], unit direction pointing out of the centre
    [E, 2], and the centre's index [E]; the start of centre k is end 2k, its end 2k + 1."""
    at, outward, owner = [], [], []
    for k, centre in enumerate(centres):
        points = centre.points
        for tip, inner in ((points[0], points[1]), (points[-1], points[-2])):
            step = tip - inner
            at.append(tip)
            outward.append(step / max(float(np.linalg.norm(step)), 1e-9))
            owner.append(k)
    return np.array(at, dtype=np.float64), np.array(outward, dtype=np.float64), np.array(owner)


def _bezier(start: np.ndarray, start_out: np.ndarray, end: np.ndarray, end_out: np.ndarray,
            chord: float, spacing: float) -> np.ndarray:
    """A cubic Bezier from ``start`` leaving along ``start_out`` to ``end`` arriving against
    ``end_out``; its handles are a third of the chord long -> [P, 2] points."""
    handles = np.stack([start, start + start_out * chord / 3, end + end_out * chord / 3, end])   # [4, 2]
    count = max(2, int(np.ceil(chord / spacing)) + 1)
    t = np.linspace(0.0, 1.0, count)[:, None]                                        # [P, 1]
    weights = ((1 - t) ** 3, 3 * t * (1 - t) ** 2, 3 * t ** 2 * (1 - t), t ** 3)     # 4 x [P, 1]
    # Summed term by term, not as a matrix product, whose BLAS kernel may round by CPU.
    return weights[0] * handles[0] + weights[1] * handles[1] + weights[2] * handles[2] + weights[3] * handles[3]
