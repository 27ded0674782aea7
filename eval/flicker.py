"""Does flicker alone move the closed-loop score? (issue 34)

``vmnbench run`` with ``benchmark.closed_loop_flicker`` drives ``closed_loop_perturbation`` at
one strength twice on the same episodes (the same episode seeds): *coherent*, the same
world-tied error at every perception update of an episode, and *flickering*, that kind of
error drawn anew at every update (``ClosedLoopConfig.perturbation_draws``,
``sim/closedloop/env.py``). Both are equally wrong at any one update; they differ only in
whether the error repeats, so the paired difference of the driving score over the episodes
(``vmn.stats.paired_comparison``, flickering minus coherent) is what flicker alone costs.

For ``lateral_shift`` the closed loop's own perturbed setting (``perturbation_draws =
"episode"``) is already the coherent one, draw for draw (one sign per episode, the same offset
along the ego's y axis every step), so when the strength is one of ``closed_loop_strengths``
that setting is the coherent row and the pair costs one added setting; otherwise a coherent
setting is added too.
"""
from __future__ import annotations

from vmn.stats import paired_comparison

#: The per-episode metrics compared, flickering minus coherent.
PAIRED_METRICS = ("score", "comfort", "progress")


def flicker_strength(bench) -> float:
    """``benchmark.closed_loop_flicker_strength``, or when it is 0 the middle of the sorted
    ``closed_loop_strengths`` (the upper middle of an even number)."""
    if bench.closed_loop_flicker_strength > 0:
        return float(bench.closed_loop_flicker_strength)
    strengths = sorted(bench.closed_loop_strengths)
    return float(strengths[len(strengths) // 2])


def flicker_settings(bench) -> dict[str, dict]:
    """Setting name -> ``ClosedLoopConfig`` overrides the pair adds to a run's closed loop
    (nothing when ``benchmark.closed_loop_flicker`` is off)."""
    if not bench.closed_loop_flicker:
        return {}
    coherent, flickering = setting_names(bench)
    base = {"map_source": "perturbed", "perturbation": bench.closed_loop_perturbation,
            "strength": flicker_strength(bench)}
    added = {flickering: {**base, "perturbation_draws": "flickering"}}
    if coherent.endswith(" coherent"):
        added = {coherent: {**base, "perturbation_draws": "coherent"}, **added}
    return added


def setting_names(bench) -> tuple[str, str]:
    """The coherent and the flickering setting's names in ``metrics["closed_loop"]``."""
    from dataclasses import replace

    from sim.closedloop.env import ClosedLoopConfig
    from sim.closedloop.perturbed_map import perturbed_setting_name

    strength = flicker_strength(bench)
    config = ClosedLoopConfig(map_source="perturbed", perturbation=bench.closed_loop_perturbation, strength=strength)
    shared = bench.closed_loop_perturbation == "lateral_shift" and strength in bench.closed_loop_strengths
    coherent = perturbed_setting_name(config) if shared else \
        perturbed_setting_name(replace(config, perturbation_draws="coherent"))
    return coherent, perturbed_setting_name(replace(config, perturbation_draws="flickering"))


def flicker_comparison(bench, results: dict, seed: int = 0) -> dict | None:
    """The pair's paired comparison from ``run_closed_loop_settings``' ``results`` (name ->
    ``{"summary", "episodes"}``): per metric of ``PAIRED_METRICS`` the mean of flickering minus
    coherent over the episodes, its 95% bootstrap interval and sign-flip p-value; each row's
    map consistency (``summary["consistency"]``). None when the pair is off."""
    if not bench.closed_loop_flicker:
        return None
    coherent, flickering = setting_names(bench)
    pair = {name: results[name]["episodes"] for name in (coherent, flickering)}
    seeds = [[episode["seed"] for episode in pair[name]] for name in (coherent, flickering)]
    if seeds[0] != seeds[1]:
        raise ValueError(f"the coherent and flickering settings drove other episodes: {seeds[0]} and {seeds[1]}")
    return {"perturbation": bench.closed_loop_perturbation, "strength": flicker_strength(bench),
            "coherent": coherent, "flickering": flickering, "episodes": len(seeds[0]),
            "paired": {metric: paired_comparison([e[metric] for e in pair[coherent]],
                                                 [e[metric] for e in pair[flickering]], seed=seed)
                       for metric in PAIRED_METRICS},
            "consistency": {"coherent": results[coherent]["summary"].get("consistency"),
                            "flickering": results[flickering]["summary"].get("consistency")}}


def flicker_sentence(comparison: dict) -> str:
    """One sentence: whether flicker alone moved the closed-loop score."""
    score = comparison["paired"]["score"]
    lo, hi = score["ci95"]
    what = (f"{comparison['perturbation']} at {comparison['strength']:g}, {comparison['episodes']} paired episodes: "
            f"flickering minus coherent driving score {score['mean_diff']:+.3f} [{lo:+.3f}, {hi:+.3f}], "
            f"p = {_p(score['p_value'])}")
    if lo > 0 or hi < 0:
        way = "raises" if score["mean_diff"] > 0 else "lowers"
        return f"Flicker alone {way} the closed-loop score ({what})."
    return (f"Flicker alone does not measurably move the closed-loop score ({what}): the interval holds 0, "
            f"so at {comparison['episodes']} episodes an effect of flicker alone lies within it.")


def _p(value: float) -> str:
    return "< 0.001" if value < 0.001 else f"{value:.3f}"
