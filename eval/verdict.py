"""The verdict at the top of ``report.md``: what the predicted map is worth downstream, and
which of the benchmark's targets this run meets.

Like the rest of the report it is computed from ``metrics.json`` alone, so ``vmnbench report``
gives the same verdict for any finished run. A target whose metrics the run lacks is left out
rather than called met or missed.

The targets (README, "Reading the result"; the first two from the paper's Table 4):

- the paper's ordering on minFDE, trajectories only > predicted map > ground-truth map, with
  95% intervals that do not overlap;
- gap closure (traj - pred) / (traj - gt) at least the paper's on minADE, minFDE and MR;
- downstream minFDE rising with perturbation strength in every family of the sweep, starting
  from the unperturbed ground-truth map;
- |Spearman rho| between map mAP and minFDE over the sweep at least ``SPEARMAN_TARGET``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

#: The paper's nuScenes Table 4 (minADE, minFDE, MR as a fraction), for comparing the shape.
PAPER_TABLE_4 = {
    "none": {"minADE": 0.909, "minFDE": 1.577, "MR": 0.196},
    "gt": {"minADE": 0.779, "minFDE": 1.390, "MR": 0.180},
    "pred": {"minADE": 0.826, "minFDE": 1.477, "MR": 0.182},
}
PAPER_GAP_CLOSURE = {"minADE": 0.64, "minFDE": 0.53, "MR": 0.88}
SPEARMAN_TARGET = 0.9
SIGNIFICANCE = 0.05   # two-sided p below this counts as a difference
SMOKE_TEST = ("**A smoke test** (`[preset] smoke_test`): this preset's tiny models show that every stage runs; "
              "what they score says nothing about a map, and no target below is judged meaningfully.")


@dataclass(frozen=True)
class Check:
    """One target: a short name, what it asks, whether the run meets it, and the numbers that decide it."""
    name: str        # "ordering", "gap_closure", "monotone" or "spearman"
    target: str
    met: bool
    measured: str


def headline(metrics: dict) -> str | None:
    """One paragraph: the predicted map's minFDE against no map and the ground-truth map, the
    share of the ground-truth map's gain it recovers, and whether its paired difference from
    no map is significant. ``None`` when the run has no predicted-map forecaster."""
    settings = metrics.get("forecasting", {})
    none, gt, pred = (settings.get(name, {}).get("minFDE") for name in ("none", "gt", "pred"))
    if not _finite(none, gt, pred):
        return None
    chamfer = metrics.get("map", {}).get("chamfer", {}).get("mAP")
    quality = f" (Chamfer mAP {100 * chamfer:.1f})" if _finite(chamfer) else ""
    protocol = metrics.get("protocol")
    where = (f"On the `{protocol['name']}` class protocol ({', '.join(protocol['classes'])} in every map setting), "
             if protocol else "")
    text = (f"{where}with the predicted map{quality} the forecaster's minFDE is {pred:.3f} m, against {none:.3f} m "
            f"with trajectories only and {gt:.3f} m with the ground-truth map.")
    text = text[0].upper() + text[1:]
    closure = metrics.get("gap_closure", {}).get("minFDE")
    gt_paired = metrics.get("paired", {}).get("gt_vs_none", {}).get("minFDE") or {}
    if gt >= none:
        text += " The ground-truth map does not help here, so there is no gain for the predicted map to recover."
    elif _finite(gt_paired.get("p_value")) and gt_paired["p_value"] >= SIGNIFICANCE:
        # A gap closure over a gain that is noise is noise too (it can come out at -20 or +20).
        text += (f" The ground-truth map's gain, {gt - none:+.3f} m (paired p = {gt_paired['p_value']:.3g}), is not "
                 f"significant, so a share of it recovered (gap closure) would say nothing.")
    elif _finite(closure):
        share = f"{100 * closure:.0f}%" if closure > 0 else "none"
        text += (f" It recovers {share} of the ground-truth map's gain (minFDE gap closure {closure:.2f}; "
                 f"the paper: {PAPER_GAP_CLOSURE['minFDE']:.2f}).")
    paired = metrics.get("paired", {}).get("pred_vs_none", {}).get("minFDE")
    found = _paired_finding(paired, ("is not significant", "is significant: the predicted map helps",
                                     "is significant: the predicted map hurts"))
    if found is not None:
        text += f" Its paired difference from trajectories only, {found}."
    # What the mapper's scores buy: the predicted-map forecaster against its twin trained and
    # scored on the same maps with every score 1 (pred-noscore, benchmark.score_ablation).
    paired = metrics.get("paired", {}).get("pred_vs_pred-noscore", {}).get("minFDE")
    found = _paired_finding(paired, ("no significant difference: the forecaster gains nothing measurable from them",
                                     "the scores help", "the scores hurt"))
    if found is not None:
        text += (f" The mapper's confidences (instance and vertex scores) against the same maps with every "
                 f"score 1: {found}.")
    return text + _bev_sentence(metrics)


#: The ways a forecaster can consume the mapper, as the verdict names them.
CONSUMERS = {"pred": "its vector map", "pred-noscore": "its vector map without scores",
             "pred+bev": "its vector map and its BEV features", "bev": "its BEV features alone"}


def _bev_sentence(metrics: dict) -> str:
    """What attending to the mapper's BEV features buys (benchmark.bev_settings), and which way of
    consuming the mapper gives the lowest minFDE; "" for a run without the BEV settings."""
    settings, paired = metrics.get("forecasting", {}), metrics.get("paired", {})
    if "pred+bev" not in settings and "bev" not in settings:
        return ""
    text = ""
    found = _paired_finding(paired.get("pred+bev_vs_pred", {}).get("minFDE"),
                            ("not significant", "the BEV features help", "the BEV features hurt"))
    if found is not None:
        text += f" The mapper's BEV features on top of its vector map, against the vector map alone: {found}."
    found = _paired_finding(paired.get("bev_vs_none", {}).get("minFDE"),
                            ("not significant", "they help", "they hurt"))
    if found is not None:
        text += f" The BEV features alone, against trajectories only: {found}."
    scored = {name: settings[name]["minFDE"] for name in CONSUMERS
              if _finite(settings.get(name, {}).get("minFDE"))}
    if scored:
        best = min(scored, key=scored.get)
        text += (f" Of the ways to consume the mapper, {CONSUMERS[best]} gives the lowest minFDE "
                 f"({scored[best]:.3f} m); the closed loop drives on vector maps only.")
    return text


def _paired_finding(paired: dict | None, findings: tuple[str, str, str]) -> str | None:
    """"<mean> m (95% [lo, hi], p = ..), <finding>" of a paired minFDE comparison, ``findings`` being
    what to say when it is not significant, when it helps, when it hurts; None without usable numbers."""
    if paired is None or not _finite(paired.get("mean_diff"), paired.get("p_value"), *paired.get("ci95", [None])):
        return None
    lo, hi = paired["ci95"]
    not_significant, helps, hurts = findings
    finding = not_significant if paired["p_value"] >= SIGNIFICANCE else helps if paired["mean_diff"] < 0 else hurts
    return f"{paired['mean_diff']:+.3f} m (95% [{lo:+.3f}, {hi:+.3f}], p = {paired['p_value']:.3g}), {finding}"


def check_targets(metrics: dict) -> list[Check]:
    """The targets this run has the metrics for, in the order of the module docstring."""
    checks = [_ordering(metrics), _gap_closure(metrics), _monotone(metrics), _spearman(metrics)]
    return [check for check in checks if check is not None]


def render_verdict(metrics: dict) -> list[str]:
    """The report's "Verdict" section as lines of Markdown; empty when nothing can be judged."""
    text, checks = headline(metrics), check_targets(metrics)
    if text is None and not checks:
        return []
    lines = ["## Verdict", ""]
    if metrics.get("run", {}).get("smoke_test"):
        lines += [SMOKE_TEST, ""]
    if text is not None:
        lines += [text, ""]
    if checks:
        lines += ["| target | met | measured |", "|---|---|---|"]
        lines += [f"| {c.target} | {'yes' if c.met else '**no**'} | {c.measured} |" for c in checks]
    return lines


def _ordering(metrics: dict) -> Check | None:
    settings = metrics.get("forecasting", {})
    names = ("none", "pred", "gt")
    for name in names:
        values = settings.get(name, {})
        if not _finite(values.get("minFDE"), *values.get("ci95", {}).get("minFDE", [None])):
            return None
    (none_lo, _), (pred_lo, pred_hi), (_, gt_hi) = (settings[name]["ci95"]["minFDE"] for name in names)
    met = none_lo > pred_hi and pred_lo > gt_hi
    measured = "; ".join(f"{name} {settings[name]['minFDE']:.3f} [{lo:.3f}, {hi:.3f}]"
                         for name in names for lo, hi in [settings[name]["ci95"]["minFDE"]])
    if not met:
        measured += "; " + _samples_needed(settings["none"]["minFDE"], none_lo, pred_hi - pred_lo,
                                           settings["gt"]["minFDE"], gt_hi, settings["none"].get("num_samples"))
    return Check("ordering", "minFDE: trajectories only > predicted map > ground-truth map, 95% intervals apart",
                 met, measured)


def _samples_needed(none: float, none_lo: float, pred_width: float, gt: float, gt_hi: float,
                    samples: int | None) -> str:
    """How far the run is from the ordering, whatever the predicted map: even midway between the
    other two, its interval fits between theirs only if the no-map-to-GT gap holds no map's lower
    half-interval, the predicted map's whole interval and the GT map's upper half. Intervals
    narrow as 1 / sqrt(samples), so the gap's shortfall, squared, is the factor of samples needed."""
    gap = none - gt
    if gap <= 0:
        return "the ground-truth map does not lower minFDE, so no test split gives this ordering"
    needed = (none - none_lo) + pred_width + (gt_hi - gt)
    if needed <= gap:
        return f"the intervals would fit in the {gap:.3f} m gap: the predicted map's place decides"
    factor = (needed / gap) ** 2
    more = f" (~{factor * samples:,.0f} samples)" if _finite(samples) else ""
    return (f"at these widths the intervals fit only in a gap of {needed:.3f} m, against {gap:.3f} m: "
            f"about {factor:.1f}x the samples{more} if the gap holds, even with the predicted map midway")


def _gap_closure(metrics: dict) -> Check | None:
    closure = metrics.get("gap_closure") or {}
    names = [name for name in PAPER_GAP_CLOSURE if name in closure]
    if not names:
        return None
    # A closure is a share of the ground-truth map's gain: where that map makes forecasts worse,
    # a large ratio means both maps hurt, not that the predicted one recovered anything.
    settings = metrics.get("forecasting", {})
    hurts = [name for name in names if _finite(settings.get("none", {}).get(name), settings.get("gt", {}).get(name))
             and settings["gt"][name] >= settings["none"][name]]
    met = not hurts and all(_finite(closure[name]) and closure[name] >= PAPER_GAP_CLOSURE[name] for name in names)
    measured = ", ".join(f"{name} {_number(closure[name])} (paper {PAPER_GAP_CLOSURE[name]:.2f})" for name in names)
    if hurts:
        measured += f"; the ground-truth map does not lower {', '.join(hurts)}"
    return Check("gap_closure", "gap closure at least the paper's", met, measured)


def _monotone(metrics: dict) -> Check | None:
    """minFDE rises strictly along each family's strengths, from the ground-truth map's own."""
    curves = metrics.get("sensitivity", {}).get("curves")
    start = metrics.get("forecasting", {}).get("gt", {}).get("minFDE")
    if not curves or not _finite(start):
        return None
    broken = []
    for family, points in curves.items():
        values = [start] + [p.get("minFDE") for p in sorted(points, key=lambda p: p["strength"])]
        if not _finite(*values) or not all(later > earlier for earlier, later in zip(values, values[1:])):
            broken.append(family)
    measured = (f"rises in all {len(curves)} families" if not broken
                else f"not monotone in {', '.join(broken)} (of {len(curves)})")
    return Check("monotone", "minFDE rises with perturbation strength in every family", not broken, measured)


def _spearman(metrics: dict) -> Check | None:
    sweep = metrics.get("sensitivity", {})
    if "spearman_map_vs_minFDE" not in sweep:
        return None
    rho = sweep["spearman_map_vs_minFDE"]
    met = _finite(rho) and abs(rho) >= SPEARMAN_TARGET   # None: undefined, e.g. a constant minFDE
    # The bars are escaped: a bare | would split the Markdown table's cell.
    return Check("spearman", f"\\|Spearman rho\\| of map mAP and minFDE over the sweep >= {SPEARMAN_TARGET}",
                 met, f"rho = {_number(rho, 3)}" if _finite(rho) else "rho undefined (a constant input)")


def _finite(*values) -> bool:
    """Whether every value is a finite number (a missing or NaN metric decides nothing)."""
    return all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in values)


def _number(value, digits: int = 2) -> str:
    return "-" if value is None else f"{value:.{digits}f}"
