"""Score forecaster checkpoints on a dataset's test, val or train split, each with the map source it was trained on.

    .venv/bin/python scripts/score_forecasters.py --data data/default \
        runs/exp-seed1-gt/model.pt runs/exp-seed1-gt/checkpoint.pt [--pred-maps maps/pred-test.jsonl]

``--map-source`` scores map models with another source than they were trained on.
A training run keeps two models: ``model.pt`` (the one ``[forecast_train] keep`` names) and
``checkpoint.pt`` (the last epoch, for ``--resume``). This scores any of them on the same
samples, so the choice between them can be checked without retraining. Prints one line a
checkpoint: minADE, minFDE, MR and the minFDE's 95% bootstrap interval. ``--paired`` adds
each checkpoint's minFDE minus the first one's on the same agents, with its interval and
p-value (``vmn.stats.paired_comparison``, as ``vmnbench run`` reports them). Models that read
the mapper's BEV features (``pred+bev``, ``bev``) need ``--bev-features DIR`` of the split;
``--mask-bev`` also scores each of them with every BEV token masked, and prints its minFDE with
the features minus without them, paired: what the features buy the trained model.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from eval.commands.train_forecast import _split_frames
from forecasting.evaluate import score
from forecasting.frames_io import load_split
from forecasting.inference import load_model
from forecasting.map_sources import PREDICTED_SOURCES, forecaster_source, reads_bev
from forecasting.metrics import forecast_errors
from forecasting.samples import extract_samples
from vmn.stats import paired_comparison


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoints", nargs="+", type=Path, help="model.pt or checkpoint.pt files")
    parser.add_argument("--data", type=Path, required=True, help="dataset root (what `vmnbench generate` wrote)")
    parser.add_argument("--kind", default="synthetic", help="dataset kind (default: synthetic)")
    parser.add_argument("--pred-maps", type=Path,
                        help="predicted maps of the test split, for `pred` and `pred-noscore` models")
    parser.add_argument("--map-source", choices=("gt", *PREDICTED_SOURCES),
                        help="score map models with this source instead of the one each was trained on "
                             "(e.g. a GT-map model on predicted maps)")
    parser.add_argument("--bev-features", action="append", type=Path, default=[], metavar="DIR",
                        help="the split's BEV features (`vmnbench predict-map --bev-out`), for models that read "
                             "them (repeatable)")
    parser.add_argument("--mask-bev", action="store_true",
                        help="also score models that read BEV features with every BEV token masked")
    parser.add_argument("--split", default="test", choices=("train", "val", "test"),
                        help="the split to score on (default: test; choose settings on val; train shows what a "
                             "model does on the frames it learnt from)")
    parser.add_argument("--seed", type=int, default=0, help="bootstrap seed (default: 0)")
    parser.add_argument("--paired", action="store_true",
                        help="also compare each checkpoint with the first on the same agents")
    args = parser.parse_args(argv)

    models = [(path, load_model(path)) for path in args.checkpoints]
    if args.kind == "synthetic":   # a generated test split alone will do
        test = load_split(args.data, args.split)
    else:
        test = _split_frames(args.data, args.kind, models[0][1].data_config)[args.split]
    samples_by_source, first, bev = {}, None, None
    for path, model in models:
        source = model.map_source
        if args.map_source and source != "none":
            source = args.map_source
        if source in PREDICTED_SOURCES and args.pred_maps is None:
            parser.error(f"{path}: a model trained on predicted maps needs --pred-maps")
        if reads_bev(source) and not args.bev_features:
            parser.error(f"{path}: a model that reads BEV features needs --bev-features")
        # Each model reads the maps as it was trained to: its class set, its derived lane centres.
        config = model.model.config
        view = (source, config.map_classes, config.lane_centres) + ((config.bev_points.tobytes(),)
                                                                   if reads_bev(source) else ())
        if view not in samples_by_source:
            map_source = forecaster_source(config, source,
                                           pred_maps=args.pred_maps if source in PREDICTED_SOURCES else None)
            samples_by_source[view] = extract_samples(test, map_source, model.data_config)
            if reads_bev(source):
                from forecasting.bev_tokens import with_bev
                from vmn.model.bev_features import BevFeatures

                bev = bev or BevFeatures(*args.bev_features)
                samples_by_source[view] = with_bev(samples_by_source[view], bev, config.bev_points)
        if reads_bev(source):
            model.check_bev(bev.fingerprint)
        samples = samples_by_source[view]
        trajs, probs = model.predict_samples(samples)
        futures = np.stack([s.future for s in samples])
        metrics = score(trajs, probs, futures, args.seed)
        low, high = metrics["ci95"]["minFDE"]
        print(f"{path}  map {source:5s}  minADE {metrics['minADE']:.3f}  minFDE {metrics['minFDE']:.3f} "
              f"[{low:.3f}, {high:.3f}]  MR {100 * metrics['MR']:.1f}%  ({len(samples)} agents)", flush=True)
        errors = forecast_errors(trajs, probs, futures)["minFDE"]
        if args.mask_bev and reads_bev(source):
            _print_masked(model, samples, errors, args.seed)
        if not args.paired:
            continue
        agents = [(s.frame_id, s.track_id) for s in samples]
        if first is None:
            first = (path, agents, errors)
            continue
        if agents != first[1]:
            raise SystemExit(f"{path}: not the agents of {first[0]}, so no paired comparison")
        paired = paired_comparison(first[2], errors, seed=args.seed)
        low, high = paired["ci95"]
        print(f"    minFDE minus {first[0]}'s: {paired['mean_diff']:+.3f} [{low:+.3f}, {high:+.3f}], "
              f"p = {paired['p_value']:.3g}", flush=True)
    return 0


def _print_masked(model, samples, read_errors: np.ndarray, seed: int) -> None:
    """One line: ``model``'s minFDE with every BEV token of ``samples`` masked, and its minFDE
    with them (``read_errors``, per agent) minus without, paired over the agents."""
    import dataclasses

    futures = np.stack([s.future for s in samples])
    masked = [dataclasses.replace(s, bev_valid=np.zeros_like(s.bev_valid)) for s in samples]
    masked_errors = forecast_errors(*model.predict_samples(masked), futures)["minFDE"]
    paired = paired_comparison(masked_errors, read_errors, seed=seed)
    low, high = paired["ci95"]
    print(f"    BEV tokens masked: minFDE {masked_errors.mean():.3f}; read minus masked "
          f"{paired['mean_diff']:+.3f} [{low:+.3f}, {high:+.3f}], p = {paired['p_value']:.3g}", flush=True)


if __name__ == "__main__":
    raise SystemExit(main())
