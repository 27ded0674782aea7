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

#: m added to ``within_reach``'s bound: far more than rounding, so that it leaves out only agents
#: that cannot touch the rollout.
REACH_SLACK = 1e-6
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
    close = within_reach(egos, agents, cfg)                                                # [R, A, T]
    touching = touches(egos, agents, close)                                                # [R]
    leaves = leaves_drivable(egos, drivable, drivable_margin)                              # [R]
    ttc = ~collides_within(egos, agents, close, cfg.ttc_threshold, cfg)                    # [R]
    comfort = comfort_within(egos, cfg)                                                    # [R]
    near = close.any(axis=-1)                                                              # [R, A]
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
    """[R, A, T] whether agent a at step t is close enough to rollout r for their boxes to touch
    within the time-to-collision horizon: their centres no farther apart than their boxes' half
    diagonals and the distance both drive in that time. The box tests are spent on these alone."""
    if not agents:
        return np.zeros((len(egos), 0, len(egos.timestamps)), dtype=bool)
    x, y, speed = (np.stack([getattr(agent, name) for agent in agents]) for name in ("x", "y", "speed"))   # [A, T]
    radii = np.hypot(egos.length, egos.width) / 2 + np.array([np.hypot(a.length, a.width) / 2 for a in agents])
    gap = np.hypot(x - egos.x[:, None], y - egos.y[:, None])                              # [R, A, T]
    return gap <= radii[:, None] + (egos.speed[:, None] + speed) * cfg.ttc_horizon + REACH_SLACK


def touches(egos: Traces, agents: list[Trace], close: np.ndarray) -> np.ndarray:
    """[R] whether rollout r's box touches an agent's at some step where they are ``close`` [R, A, T]."""
    rows, cols, steps = np.nonzero(close)
    touching = np.zeros(len(egos), dtype=bool)
    if len(rows):
        used, index = np.unique(cols, return_inverse=True)
        agent_corners = np.stack([agents[a].corners() for a in used])                     # [U, T, 4, 2]
        valid = np.stack([agents[a].valid for a in used])                                 # [U, T]
        hit = boxes_overlap(egos.corners()[rows, steps], agent_corners[index, steps]) & valid[index, steps]   # [Q]
        np.logical_or.at(touching, rows, hit)
    return touching


def collides_within(egos: Traces, agents: list[Trace], close: np.ndarray, seconds: float,
                    cfg: ScoreConfig) -> np.ndarray:
    """[R] whether ``metrics.min_time_to_collision`` of rollout r falls below ``seconds`` at some
    step, counting the agents at the steps where they are ``close`` [R, A, T] to it (all of them,
    or ``within_reach``: the others cannot touch it), without computing the rest of it: a step's
    time to collision is its first projection horizon that overlaps, so it is below ``seconds``
    exactly when one of the horizons below ``seconds`` overlaps."""
    horizons = np.arange(0.0, cfg.ttc_horizon + 1e-9, cfg.ttc_step)
    horizons = horizons[horizons < seconds]
    moving = egos.speed > cfg.stopped_speed                                                # [R, T]
    rows, cols, steps = np.nonzero(close & moving[:, None])
    collides = np.zeros(len(egos), dtype=bool)
    if not len(horizons) or not len(rows):
        return collides
    used, index = np.unique(cols, return_inverse=True)
    agent_boxes = np.stack([agents[a].projected(horizons) for a in used])                 # [U, H, T, 4, 2]
    x, y, valid = (np.stack([getattr(agents[a], name) for a in used]) for name in ("x", "y", "valid"))   # [U, T]
    heading = egos.heading[rows, steps]                                                    # [Q]
    # The agent ahead of the ego's front, as nuPlan counts time to collision.
    ahead = (np.cos(heading) * (x[index, steps] - egos.x[rows, steps])
             + np.sin(heading) * (y[index, steps] - egos.y[rows, steps]) > 0)              # [Q]
    overlap = boxes_overlap(egos.projected(horizons)[rows, :, steps], agent_boxes[index, :, steps])   # [Q, H]
    hit = overlap.any(axis=1) & valid[index, steps] & ahead                                # [Q]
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
