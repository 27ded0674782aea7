"""The map under test of ``map_source = "perturbed"``: the ground-truth map with a named
perturbation (``forecasting.perturb``), drawn over an episode as ``ClosedLoopConfig.perturbation_draws``
says, and the name of such a setting in ``metrics.json``.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from vmn.protocol import keep_classes
from vmn.types import VectorMap

if TYPE_CHECKING:
    from sim.closedloop.env import ClosedLoopConfig


def perturbed_setting_name(config: ClosedLoopConfig) -> str:
    """``<perturbation>@<strength>``, and `` <draws>`` unless they are "episode"'s: a perturbed
    setting's name in ``metrics.json`` (``vmnbench run`` and ``vmnbench closed-loop``)."""
    name = f"{config.perturbation}@{config.strength:g}"
    return name if config.perturbation_draws == "episode" else f"{name} {config.perturbation_draws}"


def perturbed_map(gt: VectorMap, config: ClosedLoopConfig, episode_seed: int, step_index: int,
                  pose: np.ndarray) -> VectorMap:
    """The map under test of ``map_source = "perturbed"`` at ``step_index`` of the episode seeded
    ``episode_seed``: ``gt`` (ego frame, at world <- ego ``pose``) with ``config.perturbation``
    drawn as ``config.perturbation_draws`` says (``ClosedLoopConfig``)."""
    from forecasting.perturb import perturb, perturb_coherent

    if config.perturbation_draws == "episode":
        # The same draws every step: a perturbation is a systematic error of the episode's map
        # (one shift, one set of dropped elements), not noise that flips sign at 10 Hz.
        return perturb(gt, config.perturbation, config.strength, np.random.default_rng(episode_seed))
    if config.perturbation_draws == "coherent":
        rng = np.random.default_rng(episode_seed)   # as "episode": the same shift, draw for draw
    else:   # flickering: one draw per perception update
        rng = np.random.default_rng([episode_seed, step_index // config.perception_every])
    # A coherent class flip may take a class outside the map's set: cut again after.
    return keep_classes(perturb_coherent(gt, config.perturbation, config.strength, rng, pose), config.map_classes)
