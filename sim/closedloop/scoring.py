"""How the planner scores its proposals: the closed-loop score's own terms
(``sim.closedloop.metrics``), on each proposal's short rollout against the agents' forecasts.

As in PDM-Closed, two multipliers (no at-fault collision, staying in the planner's drivable
area) gate a weighted mean of progress, time to collision and comfort, weighted as
``ScoreConfig.weights`` weights them in the episode's score. Speed-limit compliance, the
episode score's fourth weighted term, is left out, as PDM-Closed leaves it out: every
proposal drives towards a fraction of the limit.
"""
from __future__ import annotations

import numpy as np
import shapely

from sim.closedloop.metrics import ScoreConfig, at_fault_collisions, comfort_within, first_contacts, hit_from_behind
from sim.closedloop.trace import Trace, Traces, boxes_overlap

#: The weighted terms of a proposal's score, each weighted by ``ScoreConfig.weights[term]``.
PROPOSAL_TERMS = ("progress", "ttc", "comfort")


def proposal_scores(egos: Traces, agents: list[Trace], drivable, progress: np.ndarray, drivable_margin: float,
                    cfg: ScoreConfig) -> np.ndarray:
    """The scores [R] in [0, 1] of the ego's R rollouts ``egos`` among the forecast ``agents``.

    ``progress`` [R] is the fraction of the speed limit's distance over the horizon that each
    rollout drives (capped at 1); ``drivable`` the planner's drivable area (None: none known,
    see ``leaves_drivable``), which a footprint corner may leave by ``drivable_margin`` metres.
    The geometry runs for all rollouts at once; each rollout's score is that of its own
    ``Trace`` among the agents within its reach.
    """
    near = within_reach(egos, agents, cfg)                                                 # [R, A]
    touching = touches(egos, agents, near)                                                 # [R]
    leaves = leaves_drivable(egos, drivable, drivable_margin)                              # [R]
    ttc = ~collides_within(egos, agents, near, cfg.ttc_threshold, cfg)                     # [R]
    comfort = comfort_within(egos, cfg)                                                    # [R]
    weights = [cfg.weights[term] for term in PROPOSAL_TERMS]
    scores = np.zeros(len(egos))
    for row in range(len(egos)):
        # A rollout that touches no one has no at-fault collision: the full rule runs on the others.
        if leaves[row] or (touching[row] and at_fault_collisions(egos.trace(row), _kept(agents, near[row]), cfg)):
            continue
        terms = {"progress": min(float(progress[row]), 1.0), "ttc": float(ttc[row]), "comfort": float(comfort[row])}
        scores[row] = sum(weight * terms[term] for weight, term in zip(weights, PROPOSAL_TERMS)) / sum(weights)
    return scores


def _kept(agents: list, keep: np.ndarray) -> list:
    return [agent for agent, kept in zip(agents, keep) if kept]


def within_reach(egos: Traces, agents: list[Trace], cfg: ScoreConfig) -> np.ndarray:
    """[R, A] whether agent a comes close enough to rollout r, at the same time, to touch it or to
    matter for time to collision; the box tests are spent on these pairs alone."""
    if not agents:
        return np.zeros((len(egos), 0), dtype=bool)
    x, y, speed = (np.stack([getattr(agent, name) for agent in agents]) for name in ("x", "y", "speed"))   # [A, T]
    lengths = np.array([agent.length for agent in agents])                                 # [A]
    gap = np.hypot(x - egos.x[:, None], y - egos.y[:, None])                              # [R, A, T]
    reach = ((egos.length + lengths) / 2)[:, None] + (egos.speed[:, None] + speed) * cfg.ttc_horizon + 1.0
    return (gap < reach).any(axis=-1)


def touches(egos: Traces, agents: list[Trace], near: np.ndarray) -> np.ndarray:
    """[R] whether rollout r's box touches that of an agent within its reach at some step."""
    rows, cols = np.nonzero(near)
    touching = np.zeros(len(egos), dtype=bool)
    if len(rows):
        agent_corners = np.stack([agent.corners() for agent in agents])                   # [A, T, 4, 2]
        valid = np.stack([agent.valid for agent in agents])                               # [A, T]
        hit = (boxes_overlap(egos.corners()[rows], agent_corners[cols]) & valid[cols]).any(axis=-1)   # [P]
        np.logical_or.at(touching, rows, hit)
    return touching


def collides_within(egos: Traces, agents: list[Trace], near: np.ndarray, seconds: float,
                    cfg: ScoreConfig) -> np.ndarray:
    """[R] whether ``metrics.min_time_to_collision`` of rollout r among the agents within its reach
    falls below ``seconds`` at some step, without computing the rest of it: a step's time to
    collision is its first projection horizon that overlaps, so it is below ``seconds`` exactly
    when one of the horizons below ``seconds`` overlaps."""
    horizons = np.arange(0.0, cfg.ttc_horizon + 1e-9, cfg.ttc_step)
    horizons = horizons[horizons < seconds]
    moving = egos.speed > cfg.stopped_speed                                                # [R, T]
    rows, cols = np.nonzero(near & moving.any(axis=1)[:, None])
    collides = np.zeros(len(egos), dtype=bool)
    if not len(horizons) or not len(rows):
        return collides
    agent_boxes = np.stack([agent.projected(horizons) for agent in agents])               # [A, H, T, 4, 2]
    x, y, valid = (np.stack([getattr(agent, name) for agent in agents]) for name in ("x", "y", "valid"))   # [A, T]
    heading = egos.heading[rows]                                                           # [P, T]
    # The agent ahead of the ego's front, as nuPlan counts time to collision.
    ahead = np.cos(heading) * (x[cols] - egos.x[rows]) + np.sin(heading) * (y[cols] - egos.y[rows]) > 0
    overlap = boxes_overlap(egos.projected(horizons)[rows], agent_boxes[cols])             # [P, H, T]
    hit = (overlap & (valid[cols] & ahead & moving[rows])[:, None]).any(axis=(1, 2))      # [P]
    np.logical_or.at(collides, rows, hit)
    return collides


def leaves_drivable(egos: Traces, drivable, margin: float) -> np.ndarray:
    """[R] whether a footprint corner of rollout r lies more than ``margin`` outside ``drivable``
    (None: no drivable area, nothing to leave; an empty one is left by every corner). The
    distance is measured only for the corners outside it, which are few: every corner inside
    is at distance 0."""
    leaves = np.zeros(len(egos), dtype=bool)
    if drivable is None:
        return leaves
    corners = egos.corners().reshape(len(egos), -1, 2)                                    # [R, T * 4, 2]
    outside = ~shapely.intersects_xy(drivable, corners[..., 0], corners[..., 1])          # [R, T * 4]
    rows, points = np.nonzero(outside)
    if len(rows):
        # Against an empty area the distance is NaN, which must count as leaving it.
        far = ~(shapely.distance(shapely.points(corners[rows, points]), drivable) <= margin)
        np.logical_or.at(leaves, rows, far)
    return leaves


def time_to_contact(ego: Trace, agents: list[Trace]) -> float:
    """Seconds until the rollout ``ego`` first touches an agent anywhere but behind its rear axle
    region, whatever the ego's speed then (``at_fault_collisions`` excuses a stopped ego, so a
    rollout that brakes to a stop just as a walker steps against its front counts no collision);
    inf if it never does."""
    first = np.inf
    for _, _, t, contact in first_contacts(ego, agents):
        if not hit_from_behind(contact, (ego.x[t], ego.y[t]), ego.heading[t], ego.length):
            first = min(first, float(ego.timestamps[t] - ego.timestamps[0]))
    return first
