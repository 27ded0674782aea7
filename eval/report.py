"""``report.md`` from a run's ``metrics.json``: the tables a person reads.

The verdict (``eval.verdict``) comes first, then the tables behind it. Every
section is rendered from the metrics file alone (plus the PNGs found in
``figures/``), so ``vmnbench report`` can rebuild the report of any run. Sections
whose metrics a run does not have are left out. AP values are fractions in the
file and percentages here.
"""
from __future__ import annotations

from pathlib import Path

from eval.verdict import PAPER_GAP_CLOSURE, PAPER_TABLE_4, render_verdict

SETTING_NAMES = {"cv": "constant velocity (no learning)", "ctrv": "constant turn rate (no learning)",
                 "none": "trajectories only", "gt": "+ ground-truth map", "pred": "+ predicted map",
                 "pred-noscore": "+ predicted map, scores set to 1",
                 "pred+bev": "+ predicted map + the mapper's BEV features",
                 "bev": "+ the mapper's BEV features, no vector map"}
FORECAST_COLUMNS = ("minADE", "minFDE", "MR", "MR_nuscenes", "brier_minFDE")
CLOSED_LOOP_COLUMNS = ("episodes", "score", "at_fault_collisions", "drivable_area_compliance",
                       "progress", "min_ttc", "comfort")


def render_report(metrics: dict, run_dir: Path | None = None) -> str:
    parts = ["# vmnbench report", ""]
    run = metrics.get("run", {})
    if run:
        parts += [f"- config: `{run.get('config_path', '?')}`, seed {run.get('seed', '?')}, "
                  f"git commit `{run.get('git_commit') or 'unknown'}`, vmnbench {run.get('vmnbench_version', '?')}",
                  ""]
    for section in (render_verdict, _map_section, _consistency_section, _forecast_section, _paired_section,
                    _sensitivity_section, _closed_loop_section, _timing_section):
        lines = section(metrics)
        if lines:
            parts += lines + [""]
    if run_dir is not None:
        parts += _figures_section(Path(run_dir))
    if metrics.get("real_data"):
        from eval.realdata import render_real_data

        parts += ["", render_real_data(metrics["real_data"])]
    return "\n".join(parts).rstrip() + "\n"


def _map_section(metrics: dict) -> list[str]:
    results = metrics.get("map")
    if not results:
        return []
    lines = ["## Map quality (AP, %)", ""]
    for metric, result in results.items():
        labels = list(result["per_class"])
        lines += [f"**{metric.capitalize()}** (thresholds {', '.join(str(t) for t in result['thresholds'])} m)", "",
                  "| " + " | ".join(labels + ["mAP"]) + " |", "|" + "---|" * (len(labels) + 1),
                  "| " + " | ".join(_pct(result["per_class"][c]["AP"]) for c in labels)
                  + f" | {_pct(result['mAP'])} |", ""]
        lines += [f"Warning: {warning}" for warning in result.get("warnings", [])]
    return lines + _range_lines(metrics.get("map_by_range"))


def band_label(band: dict) -> str:
    """"0-15 m", or ">= 15 m" for a band without an end (a ``vmn.range_ap.map_ap_by_range`` entry)."""
    return f"{band['from_m']:g}-{band['to_m']:g} m" if band["to_m"] is not None else f">= {band['from_m']:g} m"


def _range_lines(bands: list | None) -> list[str]:
    """Chamfer AP by the distance of each element's centre from the ego (``vmn/range_ap.py``)."""
    if not bands:
        return []
    labels = list(bands[0]["chamfer"]["per_class"])
    lines = ["**Chamfer AP by range**: predictions and ground truth cut to the elements centred in each "
             "band of distance from the ego, then scored alone (a pair astride a band's edge counts as a "
             "miss in both bands).", "",
             "| centre from the ego | " + " | ".join(labels + ["mAP"]) + " |", "|" + "---|" * (len(labels) + 2)]
    for band in bands:
        lines.append(f"| {band_label(band)} | " + " | ".join(_pct(band["chamfer"]["per_class"][c]) for c in labels)
                     + f" | {_pct(band['chamfer']['mAP'])} |")
    return lines + [""]


def _consistency_section(metrics: dict) -> list[str]:
    """The predicted map's frame-to-frame consistency (``vmn/consistency.py``) beside the ground
    truth's own, which is the floor the protocol's resampling leaves."""
    result = metrics.get("consistency")
    if not result:
        return []
    floor = result.get("ground_truth") or {}
    lines = ["## Temporal consistency of the predicted map", "",
             f"Consecutive test frames of each scene brought into one frame by the ego motion and matched "
             f"within {result['threshold']:g} m ({result['num_pairs']} frame pairs in {result['num_scenes']} "
             f"scenes): the share of elements that persist, their mean displacement (m), and C-AP, the AP "
             f"that counts a true positive only where the element was one in the frame before too.", "",
             "| class | persistence % | displacement m | AP % | C-AP % | ground truth's persistence % |",
             "|---|---|---|---|---|---|"]
    for label, values in result["per_class"].items():
        own = floor.get("per_class", {}).get(label, {})
        lines.append(f"| {label} | {_pct(values['persistence'])} | {_num(values['displacement'], 2)} | "
                     f"{_pct(values['AP'])} | {_pct(values['C-AP'])} | {_pct(own.get('persistence'))} |")
    lines.append(f"| all | {_pct(result['persistence'])} | {_num(result['displacement'], 2)} | "
                 f"{_pct(result['mAP'])} | {_pct(result['C-mAP'])} | {_pct(floor.get('persistence'))} |")
    return lines


def _forecast_section(metrics: dict) -> list[str]:
    settings = metrics.get("forecasting")
    if not settings:
        return []
    some = next(iter(settings.values()))
    columns = [c for c in FORECAST_COLUMNS if c in some]
    lines = ["## Motion forecasting (the paper's Table 4 on this data)", "",
             f"{some.get('num_samples', '?')} samples (the same for every setting); 95% bootstrap intervals "
             "over samples in brackets; MR in %.", ""]
    protocol = protocol_sentence(metrics)
    if protocol:
        lines += [protocol, ""]
    lines += [
             "| setting | " + " | ".join(columns) + " |", "|---|" + "---|" * len(columns)]
    for name, values in settings.items():
        cells = [_value_with_ci(values, c) for c in columns]
        lines.append(f"| {SETTING_NAMES.get(name, name)} | " + " | ".join(cells) + " |")
    warm = metrics.get("run", {}).get("forecast_pred") or {}
    if warm.get("init") == "gt" and "pred" in settings:
        changed = ", ".join(f"{k} {v}" for k, v in warm.get("train", {}).items()) or "none"
        lines += ["", "The predicted-map forecaster began from the ground-truth-map one (`[forecast_pred] init = "
                  f"\"gt\"`; its own `[forecast_train]` fields: {changed})."]
        if "bev" in settings:
            lines += ["The BEV forecasters began the same way: the predicted map + BEV one from the ground-truth-map "
                      "forecaster, the BEV-only one from the trajectories-only forecaster, their BEV attention fresh."]
    closure = metrics.get("gap_closure")
    if closure:
        lines += ["", "Gap closure (traj - pred) / (traj - gt): "
                  + ", ".join(f"{k} {_num(v, 2)} (paper {PAPER_GAP_CLOSURE.get(k, float('nan')):.2f})"
                              for k, v in closure.items())]
    for setting, values in (metrics.get("gap_closure_bev") or {}).items():
        lines += ["", f"Gap closure of {SETTING_NAMES.get(setting, setting)}, (traj - {setting}) / (traj - gt): "
                  + ", ".join(f"{k} {_num(v, 2)}" for k, v in values.items())]
    lines += ["", "The paper's nuScenes numbers, for the shape: "
              + "; ".join(f"{SETTING_NAMES[k]} {v['minADE']:.3f} / {v['minFDE']:.3f} / {100 * v['MR']:.1f}"
                          for k, v in PAPER_TABLE_4.items()) + " (minADE / minFDE / MR%)."]
    return lines


def protocol_sentence(metrics: dict) -> str | None:
    """Which classes each map setting handed the forecasters (``metrics.json`` ``protocol``)."""
    protocol = metrics.get("protocol")
    if not protocol:
        return None
    classes = ", ".join(protocol["classes"])
    text = (f"Class protocol `{protocol['name']}`: the ground-truth, predicted and perturbed maps all carry "
            f"{classes}; trajectories only carries no map.")
    lanes = protocol.get("lane_centres")
    if lanes not in (None, "none"):
        through = " and join through junctions" if lanes == "derived_connected" else ""
        text += (f" The map forecasters add lane centres they derive from each map's own dividers and "
                 f"boundaries{through} (`forecast_model.lane_centres = \"{lanes}\"`).")
    return text


def _paired_section(metrics: dict) -> list[str]:
    paired = metrics.get("paired")
    if not paired:
        return []
    lines = ["## Paired comparisons (same samples)", "",
             "Mean differences with 95% BCa bootstrap intervals; p from a two-sided permutation test that "
             "swaps each sample's pair.", "",
             "| comparison | metric | mean difference | 95% interval | p |", "|---|---|---|---|---|"]
    for name, per_metric in paired.items():
        for metric, result in per_metric.items():
            lo, hi = result["ci95"]
            lines.append(f"| {name.replace('_', ' ')} | {metric} | {result['mean_diff']:+.4f} | "
                         f"[{lo:+.4f}, {hi:+.4f}] | {_p(result['p_value'])} |")
    return lines


def _sensitivity_section(metrics: dict) -> list[str]:
    sweep = metrics.get("sensitivity")
    if not sweep:
        return []
    lines = ["## Sensitivity: downstream error against map quality", "",
             f"Spearman correlation between map mAP and minFDE over all perturbations: "
             f"{_num(sweep.get('spearman_map_vs_minFDE'), 3)}", "",
             "| perturbation | strength | map mAP (%) | minADE | minFDE | MR (%) |", "|---|---|---|---|---|---|"]
    for family, points in sweep.get("curves", {}).items():
        for point in points:
            lines.append(f"| {family} | {point['strength']:g} | {_pct(point.get('mAP'))} | "
                         f"{_num(point.get('minADE'), 3)} | {_num(point.get('minFDE'), 3)} | {_pct(point.get('MR'))} |")
    return lines


def _closed_loop_section(metrics: dict) -> list[str]:
    settings = metrics.get("closed_loop")
    if not settings:
        return []
    lines = ["## Closed loop (nuPlan-style score)", "",
             "Settings from best to worst score (95% bootstrap intervals over episodes). Map persistence "
             "and displacement: the temporal consistency of the maps the planner saw at the perception "
             "updates of each episode (`vmn/consistency.py`), averaged over the episodes.", "",
             "| map | " + " | ".join(CLOSED_LOOP_COLUMNS) + " | map persistence % | map displacement m |",
             "|---|" + "---|" * (len(CLOSED_LOOP_COLUMNS) + 2)]
    for name, values in sorted(settings.items(), key=lambda item: -item[1].get("score", 0.0)):
        consistency = values.get("consistency") or {}
        lines.append(f"| {name} | " + " | ".join(_value_with_ci(values, c) for c in CLOSED_LOOP_COLUMNS)
                     + f" | {_pct(consistency.get('persistence'))} | {_num(consistency.get('displacement'), 2)} |")
    sweep = metrics.get("closed_loop_sensitivity")
    if sweep:
        lines += ["", f"Closed-loop score against map quality ({sweep['perturbation']}; Chamfer mAP of the "
                      f"same perturbation on the test maps):", "",
                  "| setting | map mAP | score |", "|---|---|---|"]
        lines += [f"| {p['setting']} | {_pct(p['mAP'])} | {_num(p['score'], 3)} |" for p in sweep["points"]]
        lines += ["", f"Spearman correlation between map mAP and closed-loop score: "
                      f"{_num(sweep.get('spearman_map_vs_score'), 3)}"]
    lines += _flicker_lines(metrics.get("closed_loop_flicker"))
    return lines


def _flicker_lines(flicker: dict | None) -> list[str]:
    """The coherent-vs-flickering pair (``eval/flicker.py``): both rows, their paired differences."""
    if not flicker:
        return []
    from eval.flicker import flicker_sentence

    lines = ["", f"Coherent against flickering maps ({flicker['perturbation']} at {flicker['strength']:g}): "
                 f"`{flicker['coherent']}` carries the same error, tied to the world, at every perception update "
                 f"of an episode; `{flicker['flickering']}` draws that kind of error anew at every update. Paired "
                 f"over the same {flicker['episodes']} episodes, flickering minus coherent:", "",
             "| metric | mean difference | 95% interval | p |", "|---|---|---|---|"]
    for metric, result in flicker["paired"].items():
        lo, hi = result["ci95"]
        lines.append(f"| {metric} | {result['mean_diff']:+.3f} | [{lo:+.3f}, {hi:+.3f}] | {_p(result['p_value'])} |")
    consistency = flicker.get("consistency") or {}
    coherent, flickering = consistency.get("coherent") or {}, consistency.get("flickering") or {}
    lines += ["", f"Map persistence {_pct(coherent.get('persistence'))}% coherent, "
                  f"{_pct(flickering.get('persistence'))}% flickering. {flicker_sentence(flicker)}"]
    return lines


def _timing_section(metrics: dict) -> list[str]:
    timings = metrics.get("timings")
    if not timings:
        return []
    lines = ["## Stage timings", "", "| stage | seconds |", "|---|---|"]
    lines += [f"| {stage} | {seconds:.1f} |" for stage, seconds in timings.items()]
    return lines


def _figures_section(run_dir: Path) -> list[str]:
    figures = sorted((run_dir / "figures").glob("*.png"))
    if not figures:
        return []
    lines = ["## Figures", ""]
    for figure in figures:
        lines += [f"![{figure.stem}](figures/{figure.name})", ""]
    return lines


def _value_with_ci(values: dict, column: str) -> str:
    value = values.get(column)
    if value is None:
        return "-"
    scale = 100.0 if column.startswith("MR") else 1.0
    text = f"{value * scale:.3f}" if isinstance(value, float) else str(value)
    interval = values.get("ci95", {}).get(column)
    if interval:
        text += f" [{interval[0] * scale:.3f}, {interval[1] * scale:.3f}]"
    return text


def _pct(value) -> str:
    return "-" if value is None else f"{100 * value:.1f}"


def _num(value, digits: int) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def _p(value: float) -> str:
    return "< 0.001" if value < 0.001 else f"{value:.3f}"
