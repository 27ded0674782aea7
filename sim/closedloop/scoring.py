"""How the planner scores one proposal: the closed-loop score's own terms
(``sim.closedloop.metrics``), on the proposal's short rollout against the agents' forecasts.

As in PDM-Closed, two multipliers (no at-fault collision, staying in the planner's drivable
area) gate a weighted mean of progress, time to collision and comfort, weighted as
``ScoreConfig.weights`` weights them in the episode's score. Speed-limit compliance, the
episode score's fourth weighted term, is left out, as PDM-Closed leaves it out: every
proposal drives towards a fraction of the limit.
"""
from __future__ import annotations

import numpy as np
import shapely

from sim.closedloop.metrics import (
    ScoreConfig,
    at_fault_collisions,
    collides_within,
    comfort_score,
    first_contacts,
    hit_from_behind,
)
from sim.closedloop.trace import Trace

#: The weighted terms of a proposal's score, each weighted by ``ScoreConfig.weights[term]``.
PROPOSAL_TERMS = ("progress", "ttc", "comfort")


def proposal_score(ego: Trace, agents: list[Trace], drivable, progress: float, drivable_margin: float,
                   cfg: ScoreConfig) -> float:
    """The score in [0, 1] of the ego's rollout ``ego`` among the forecast ``agents``.

    ``progress`` is the fraction of the speed limit's distance over the horizon that the
    rollout drives (capped at 1); ``drivable`` the planner's drivable area (None: none known,
    see ``leaves_drivable``), which a footprint corner may leave by ``drivable_margin`` metres.
    """
    near = agents_within_reach(ego, agents, cfg)
    # Where either multiplier is 0 the weighted terms count for nothing, so they are computed
    # only where both are 1.
    if at_fault_collisions(ego, near, cfg) or leaves_drivable(ego, drivable, drivable_margin):
        return 0.0
    terms = {"progress": min(progress, 1.0),
             "ttc": float(not collides_within(ego, near, cfg.ttc_threshold, cfg)),
             "comfort": comfort_score(ego, cfg)}
    weights = [cfg.weights[term] for term in PROPOSAL_TERMS]
    return sum(weight * terms[term] for weight, term in zip(weights, PROPOSAL_TERMS)) / sum(weights)


def leaves_drivable(ego: Trace, drivable, margin: float) -> bool:
    """Whether a footprint corner of ``ego`` lies more than ``margin`` outside ``drivable``
    (None: no drivable area, nothing to leave; an empty one is left by every corner). The
    distance is measured only for the corners outside it, which are few: every corner inside
    is at distance 0."""
    if drivable is None:
        return False
    corners = ego.corners().reshape(-1, 2)
    outside = corners[~shapely.intersects_xy(drivable, corners[:, 0], corners[:, 1])]
    # Against an empty area the distance is NaN, which must count as leaving it.
    return len(outside) > 0 and not float(np.max(shapely.distance(shapely.points(outside), drivable))) <= margin


def agents_within_reach(ego: Trace, agents: list[Trace], cfg: ScoreConfig) -> list[Trace]:
    """The agents that come close enough to the proposal, at the same time, to touch it or to
    matter for time to collision; the shapely checks are spent on these alone."""
    out = []
    for agent in agents:
        gap = np.hypot(agent.x - ego.x, agent.y - ego.y)
        reach = (ego.length + agent.length) / 2 + (ego.speed + agent.speed) * cfg.ttc_horizon + 1.0
        if np.any(gap < reach):
            out.append(agent)
    return out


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
