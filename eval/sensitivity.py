"""The sensitivity sweep of ``vmnbench run``: map quality against downstream error, the
ground-truth-map forecaster fed each perturbation family at each strength on the test split."""
from __future__ import annotations

import numpy as np

from eval.run_context import RunContext
from eval.stats import spearman
from forecasting.evaluate import score
from forecasting.map_sources import ForecasterMap, build_map_source
from forecasting.samples import with_maps
from vmn.metrics import map_ap
from vmn.parallel import forked_imap


def sensitivity_sweep(run: RunContext, gt_model, test_frames: list, test_samples: list, gt_test: list) -> dict:
    """Map quality against downstream error: the GT-map forecaster fed perturbed maps
    (on ``test_samples``, the test split's samples, each setting's maps swapped in).
    The settings are independent, so ``benchmark.workers`` processes share them out."""
    bench = run.bench
    settings = [(family, strength) for family in bench.perturbations for strength in bench.strengths
                if not (family in ("dropout", "class_flip", "truncation") and strength > 1)]
    state = (gt_model, test_frames, test_samples, gt_test, run.seed, run.classes)
    curves, map_quality, downstream = {family: [] for family in bench.perturbations}, [], []
    for (family, strength), point in zip(settings, forked_imap(sweep_point, state, settings, bench.workers)):
        curves[family].append(point)
        map_quality.append(point["mAP"])
        downstream.append(point["minFDE"])
        run.log(f"[sensitivity] {family} {strength:g}: mAP {100 * point['mAP']:.1f}, minFDE {point['minFDE']:.3f}")
    return {"spearman_map_vs_minFDE": spearman(map_quality, downstream), "curves": curves}


def sweep_point(state: tuple, setting: tuple[str, float]) -> dict:
    """One perturbation family at one strength: the perturbed maps' Chamfer mAP over the
    protocol's classes and the GT-map forecaster's errors on them (the same perturbed maps, with
    the lane centres that forecaster derives from them)."""
    gt_model, test_frames, test_samples, gt_test, seed, classes = state
    family, strength = setting
    source = build_map_source("perturbed", perturbation=family, strength=strength, seed=seed, classes=classes)
    quality = perturbed_quality(source, test_frames, gt_test, classes)
    trajs, probs = gt_model.predict_samples(with_maps(test_samples, test_frames,
                                                      ForecasterMap(source, gt_model.model.config)))
    result = score(trajs, probs, np.stack([s.future for s in test_samples]), seed)
    return {"strength": strength, "mAP": quality, "minADE": result["minADE"], "minFDE": result["minFDE"],
            "MR": result["MR"]}


def perturbed_quality(source, test_frames, gt_test, classes) -> float:
    """Chamfer mAP of a perturbed map source on the test frames, over ``classes``."""
    return map_ap([source(f) for f in test_frames], gt_test, "chamfer", classes=classes)["mAP"]
