"""``vmnbench train-forecast``: train the forecaster on one map source, score it on the test split.

Writes into ``--out``: ``model.pt`` (best epoch), ``checkpoint.pt`` (last epoch,
for ``--resume``), ``log.jsonl``, ``run.json`` (config, seed, versions),
``metrics.json`` (the model and the CV / CTRV baselines on the test split, with
bootstrap 95% intervals) and ``forecasts-test.jsonl`` (format in
``forecasting/inference.py``).

Every map source is cut to the class protocol's classes, as in ``vmnbench run``
(``benchmark.map_classes``; by default the classes ``map_model`` predicts), and the
model records them (``forecast_model.map_classes``).

``--map-source pred+bev`` and ``bev`` also read the mapper's BEV features at points around
each agent (``forecasting/bev_tokens.py``): ``--bev-features DIR`` (repeatable, e.g. one folder
per split) names the folders of ``vmnbench predict-map --bev-out``, which must cover every
frame used and come from one map model. ``--init-from`` may then name the same forecaster
without BEV attention (e.g. the GT-map model for ``pred+bev``, the no-map one for ``bev``): the
attention starts fresh.

``--extra-data ROOT`` (repeatable) adds another dataset's train split to the training
scenes; validation and test stay on ``--data``'s.

``--kind av2`` reads a folder of Argoverse 2 sensor logs instead: tracks from each
log's ``annotations.feather`` at its 10 Hz annotation frames, with the log's map as
the ``gt`` source; the last log (by id) is the test split, the others train, the
last part of each train log is val (``forecasting.datasets.av2.forecast_splits``).
``--kind av2-scenarios`` reads Argoverse 2 motion-forecasting scenarios: one frame a
scenario at its last observed step, seen from the focal track, its split the nearest
folder named train / val / test below the root, test for loose scenarios
(``forecasting.datasets.av2.scenario_splits``).

``--test-data ROOT2 [--test-kind KIND]`` scores on the test split of another dataset
instead (e.g. train on sensor logs, score on scenarios); ``--dataset`` and ``--root``
are the same options as ``--kind`` and ``--data``.

Under ``torchrun --nproc_per_node N`` the processes share each step's batches (DDP,
``forecasting/train.py``) and rank 0 writes everything.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from eval.run_config import RunConfig
from forecasting.baselines import BASELINES
from forecasting.evaluate import score
from forecasting.frames_io import load_split
from forecasting.inference import forecast_records, load_model, write_forecasts
from forecasting.map_sources import MAP_SOURCES, PREDICTED_SOURCES, forecaster_source, reads_bev, reads_vector_map
from forecasting.model import ForecastModelConfig
from forecasting.perturb import PERTURBATIONS
from forecasting.samples import ForecastDataConfig, extract_samples, extract_training_samples
from forecasting.train import train
from vmn.device import add_device_argument
from vmn.io import write_json
from vmn.types import Frame

NAME = "train-forecast"
KINDS = ("synthetic", "av2", "av2-scenarios", "nuscenes")
HELP = ("Train the mmTransformer-style forecaster with a map source (none, gt, pred, perturbed, pred+bev, bev) "
        "and score it")
METRICS_SCHEMA_VERSION = 1


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--map-source", required=True, choices=MAP_SOURCES, help="map the model trains with")
    parser.add_argument("--data", "--root", dest="data", required=True, type=Path, metavar="ROOT",
                        help="a `vmnbench generate` dataset, or a folder of <split>/frames.jsonl "
                             "(see forecasting/frames_io.py); with --kind av2, a folder of Argoverse 2 sensor logs; "
                             "with --kind av2-scenarios, a folder of Argoverse 2 forecasting scenarios "
                             "(--root is the same option)")
    parser.add_argument("--kind", "--dataset", dest="kind", default="synthetic", choices=KINDS, metavar="KIND",
                        help="dataset kind: synthetic (default), av2, av2-scenarios or nuscenes (--dataset is "
                             "the same option). av2: sensor logs sorted by id, the last one tests, the others train "
                             "(their last part: val). "
                             "av2-scenarios: each scenario's split is the nearest folder named train, val or test "
                             "below ROOT (the official ROOT/{train,val,test}/<id>/ layout); loose scenarios test. "
                             "nuscenes: a nuScenes root (v1.0-trainval/ or v1.0-mini/ tables and maps/expansion/; "
                             "no sensor files needed), the paper's protocol on the 2 Hz keyframes, which needs "
                             "--set forecast_data.dt=0.5 --set forecast_data.history_steps=3 "
                             "--set forecast_data.future_steps=6 --set forecast_data.train_offsets_steps=[0] "
                             "(1 s of history, 3 s of future); the devkit's val (mini_val) scenes test, its train "
                             "(mini_train) scenes train, every 10th of them by name is val")
    parser.add_argument("--extra-data", action="append", type=Path, default=[], metavar="ROOT",
                        help="another dataset of the same kind whose train split joins DATA's (repeatable): more "
                             "scenes to learn from, e.g. `vmnbench generate --seed 19 --splits train --set "
                             "sensors.cameras=false --set sensors.lidar=false` (the forecaster reads tracks and "
                             "maps only, so scenes without sensors are cheap); validation and test stay DATA's")
    parser.add_argument("--test-data", type=Path, metavar="ROOT2",
                        help="score on the test split of this dataset instead of ROOT's, e.g. forecasting "
                             "scenarios for a model trained on sensor logs (a folder of loose scenarios is "
                             "all test)")
    parser.add_argument("--test-kind", choices=KINDS, metavar="KIND",
                        help="dataset kind of --test-data, as for --kind (default: --kind)")
    parser.add_argument("--out", required=True, type=Path, help="run folder to write")
    parser.add_argument("--eval-map-source", choices=MAP_SOURCES,
                        help="map the test split is scored with (default: the training one)")
    parser.add_argument("--pred-maps", type=Path,
                        help="predicted maps, JSON Lines by frame id, covering every split used (for 'pred')")
    parser.add_argument("--bev-features", action="append", type=Path, default=[], metavar="DIR",
                        help="for 'pred+bev' and 'bev': a folder of `vmnbench predict-map --bev-out` features "
                             "(repeatable, e.g. one per split); together they cover every frame used")
    parser.add_argument("--perturbation", choices=PERTURBATIONS, help="degradation for 'perturbed'")
    parser.add_argument("--strength", type=float, default=None, help="perturbation strength (default: 1.0)")
    parser.add_argument("--resume", action="store_true",
                        help="continue from OUT/checkpoint.pt if it exists (a finished run is only re-scored, "
                             "e.g. with another --eval-map-source)")
    parser.add_argument("--init-from", type=Path, metavar="MODEL_PT",
                        help="start from this forecaster's weights and RTS regions (same [forecast_model]; e.g. "
                             "a GT-map model.pt for a predicted-map run); ignored when --resume finds a checkpoint")
    add_device_argument(parser)
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def run(args: argparse.Namespace, config: RunConfig) -> int:
    from eval.map_protocol import protocol_classes, with_protocol

    # The forecaster reads the protocol's classes, as in a benchmark run (benchmark.map_classes).
    config = with_protocol(config, protocol_classes(config, args.pred_maps))
    data_config, model_config, train_config = config.forecast_data, config.forecast_model, config.forecast_train
    eval_source_name = args.eval_map_source or args.map_source
    if ((reads_vector_map(args.map_source), reads_bev(args.map_source))
            != (reads_vector_map(eval_source_name), reads_bev(eval_source_name))):
        raise ValueError(f"--eval-map-source {eval_source_name}: a model trained with map source "
                         f"{args.map_source!r} cannot be scored with {eval_source_name!r}")
    if reads_bev(args.map_source) != bool(args.bev_features):
        raise ValueError(f"--bev-features goes with --map-source pred+bev or bev, and they need it; "
                         f"this run uses {args.map_source!r}")
    if args.extra_data and (args.map_source in PREDICTED_SOURCES or reads_bev(args.map_source)):
        raise ValueError("--extra-data: predicted maps (--pred-maps) and BEV features cover DATA's frames only; "
                         "train a pred-map or BEV forecaster on DATA alone")
    if args.test_kind and not args.test_data:
        raise ValueError("--test-kind goes with --test-data")
    sources = {args.map_source, eval_source_name}
    for option, value, readers in (("--pred-maps", args.pred_maps, PREDICTED_SOURCES),
                                   ("--perturbation", args.perturbation, ("perturbed",)),
                                   ("--strength", args.strength, ("perturbed",))):
        if value is not None and not sources & set(readers):
            named = " or ".join(readers)
            raise ValueError(f"{option} goes with --map-source {named} (or --eval-map-source {named}); "
                             f"this run uses {' and '.join(sorted(sources))}")
    args.strength = 1.0 if args.strength is None else args.strength
    if "perturbed" in sources and not args.strength > 0:
        raise ValueError(f"--strength: a perturbed map needs a strength above 0 (at 0 it is the ground-truth "
                         f"map), got {args.strength}")
    train_source = _source(args.map_source, args, model_config)
    eval_source = _source(eval_source_name, args, model_config)
    test_root, test_kind = args.test_data or args.data, args.test_kind or args.kind

    from eval.config import write_run_info
    from vmn.distributed import rank_and_world

    rank, _ = rank_and_world()
    if rank == 0:
        write_run_info(args.out, config, args.seed, " ".join(["vmnbench"] + sys.argv[1:]))
    started = time.time()
    frames = _split_frames(args.data, args.kind, data_config)
    if args.kind == "av2-scenarios" and not (frames["train"] and frames["val"]):
        raise ValueError(f"{args.data}: training needs scenarios under a folder named train and under one named "
                         f"val (found {len(frames['train'])} and {len(frames['val'])}); a scenario's split is the "
                         f"nearest folder named train, val or test below the root, and loose scenarios are test "
                         f"only (score them with --test-data)")
    for root in args.extra_data:
        extra = _train_frames(root, args.kind, data_config)
        if not extra:
            raise ValueError(f"--extra-data {root}: the train split has no frames")
        frames["train"] = frames["train"] + extra
    if args.test_data:
        frames["test"] = _split_frames(test_root, test_kind, data_config)["test"]
    train_samples = extract_training_samples(frames["train"], train_source, data_config)
    val_samples = extract_samples(frames["val"], train_source, data_config)
    test_samples = extract_samples(frames["test"], eval_source, data_config)
    bev_weights = None
    if args.bev_features:
        from forecasting.bev_tokens import with_bev
        from vmn.model.bev_features import BevFeatures

        bev = BevFeatures(*args.bev_features)
        if bev.shape[0] != model_config.bev_channels:
            raise ValueError(f"--bev-features: the features have {bev.shape[0]} channels and the forecaster reads "
                             f"{model_config.bev_channels}; give --set forecast_model.bev_channels={bev.shape[0]}")
        bev_weights = bev.fingerprint
        train_samples, val_samples, test_samples = (with_bev(samples, bev, model_config.bev_points)
                                                    for samples in (train_samples, val_samples, test_samples))
    if rank == 0:
        print(f"samples: {len(train_samples)} train, {len(val_samples)} val, {len(test_samples)} test "
              f"(map source {args.map_source}, scored with {eval_source_name} on {test_kind} {test_root})")
    if not test_samples:
        raise ValueError(f"{test_root}: the test split has no forecasting samples")

    result = train(train_samples, val_samples, model_config, train_config, data_config, args.out,
                   args.map_source, seed=args.seed, resume=args.resume, progress=not args.no_progress,
                   init_from=args.init_from, device=args.device, bev_weights=bev_weights)
    train_seconds = time.time() - started
    if rank != 0:   # rank 0 scores the model and writes the files
        return 0

    model = load_model(args.out / "model.pt")
    model.check_bev(bev_weights)
    started = time.time()
    trajs, probs = model.predict_samples(test_samples)
    predict_seconds = time.time() - started
    gt = np.stack([s.future for s in test_samples])
    forecasting = {args.map_source: score(trajs, probs, gt, args.seed)}
    for name, baseline in BASELINES.items():
        forecasting[name] = score(*baseline(test_samples, model_config.num_modes, data_config.dt), gt, args.seed)
    write_forecasts(args.out / "forecasts-test.jsonl", forecast_records(test_samples, trajs, probs))
    write_json(args.out / "metrics.json", {
        "schema_version": METRICS_SCHEMA_VERSION,
        "forecasting": forecasting,
        "map_source": args.map_source, "eval_map_source": eval_source_name,
        "test_data": {"root": str(test_root), "kind": test_kind},
        "perturbation": ({"name": args.perturbation, "strength": args.strength}
                         if "perturbed" in (args.map_source, eval_source_name) else None),
        "init_from": str(args.init_from) if args.init_from else None,
        "validation_best": result["best"],
        "timing": {"train_seconds": round(train_seconds, 1),
                   "test_agents_per_second": round(len(test_samples) / max(predict_seconds, 1e-9), 1)},
    })
    print(format_table(forecasting))
    print(f"wrote {args.out / 'metrics.json'}")
    return 0


def _split_frames(data: Path, kind: str, data_config: ForecastDataConfig) -> dict[str, list[Frame]]:
    """{"train", "val", "test"} -> frames."""
    horizon_s = data_config.future_steps * data_config.dt
    if kind == "av2":
        from forecasting.datasets.av2 import forecast_splits

        return forecast_splits(data, horizon_s=horizon_s)
    if kind == "av2-scenarios":
        from forecasting.datasets.av2 import scenario_splits

        return scenario_splits(data, history_s=(data_config.history_steps - 1) * data_config.dt,
                               horizon_s=horizon_s)
    if kind == "nuscenes":
        from forecasting.datasets.nuscenes import forecast_splits as nuscenes_splits

        return nuscenes_splits(data, dt=data_config.dt, train_offsets_steps=data_config.train_offsets_steps)
    return {split: load_split(data, split) for split in ("train", "val", "test")}


def _train_frames(data: Path, kind: str, data_config: ForecastDataConfig) -> list[Frame]:
    """The train split's frames of ``data`` (a generated dataset's other splits are not read)."""
    if kind == "synthetic":
        return load_split(data, "train")
    return _split_frames(data, kind, data_config)["train"]


def _source(name: str, args: argparse.Namespace, model_config: ForecastModelConfig):
    """The map source ``name`` as this forecaster reads it: cut to ``forecast_model.map_classes``,
    with the lane centres ``forecast_model.lane_centres`` asks for."""
    return forecaster_source(model_config, name, pred_maps=args.pred_maps, perturbation=args.perturbation,
                             strength=args.strength, seed=args.seed)


def format_table(results: dict) -> str:
    lines = [f"{'model':>10} | {'minADE':>8} | {'minFDE':>8} | {'MR %':>6} | {'brier-minFDE':>12}"]
    for name, m in results.items():
        lines.append(f"{name:>10} | {m['minADE']:8.3f} | {m['minFDE']:8.3f} | {100 * m['MR']:6.1f} | "
                     f"{m['brier_minFDE']:12.3f}")
    return "\n".join(lines)
