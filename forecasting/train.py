"""Training: a plain loop over pre-collated samples (AdamW, cosine schedule, RTS loss).

``train(...)`` writes into ``out_dir``: ``checkpoint.pt`` after every epoch (for
``resume``), ``model.pt`` (the model to use: the last epoch's, or with ``keep = "best_val"``
the one of the best validation minFDE), and one JSON line per epoch in ``log.jsonl``.
The batch order of epoch e depends on (seed, e) only, so a resumed run visits the same
batches as an uninterrupted one.

Under ``torchrun`` (WORLD_SIZE > 1) every process cuts the same batches and trains on its
round-robin share of them with DistributedDataParallel (gloo on CPU); rank 0 validates and
writes the files. N processes with ``batch_size`` b take the steps that one process takes
with batch size N x b, since the loss is a mean over the batch.
"""
from __future__ import annotations

import ctypes
import functools
import json
import math
import sys
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel
from tqdm import tqdm

from forecasting import checkpoint
from forecasting.encoding import collate, index_batch, mirrored
from forecasting.map_sources import check_classes, reads_bev, reads_vector_map
from forecasting.metrics import forecast_metrics
from forecasting.model import BEV_BRANCH_FIELDS, MIN_GEMM_ROWS, ForecastModelConfig, Forecaster, build
from forecasting.rts import assign_regions, fit_region_centers, rts_loss
from forecasting.samples import ForecastDataConfig, ForecastSample
from vmn.device import cuda_rng_state, restore_cuda_rng, to_cpu, training_device
from vmn.distributed import deal, rank_and_world
from vmn.io import file_hash


KEEP_CHOICES = ("last", "best_val")
# Samples per forward pass at inference: a few hundred keep the [batch x 36 proposals] tensors
# in cache and still give two threads enough work (benchmarks/bench_forecast.py, BENCHMARKS.md).
INFERENCE_BATCH = 256


# Fields only the BEV attention's training reads: a forecaster without it trains the same whatever they are.
BEV_TRAIN_FIELDS = ("bev_lr_scale",)


@dataclass
class ForecastTrainConfig:
    """The ``[forecast_train]`` table. Defaults are the CPU preset."""

    epochs: int = 6                    # of 5x the keyframe samples (train_offsets_steps); 144 scenes
    batch_size: int = 64
    lr: float = 1e-3
    min_lr_fraction: float = 0.05    # the cosine schedule ends at lr * this
    weight_decay: float = 1e-4
    grad_clip: float = 1.0
    confidence_weight: float = 1.0
    mirror_prob: float = 0.5           # chance that a training sample is mirrored left to right each time it is drawn
    # Which epoch becomes model.pt: "last" (the end of the cosine schedule) or "best_val". On a
    # validation split of 4 scenes minFDE moved by more between the last epochs than the epochs
    # differed, so picking by validation picked noise (BENCHMARKS.md, "Forecaster").
    keep: str = "last"
    # The BEV attention's parameters (all named bev_*) learn at lr x this, so that the new branch
    # can move faster than the warm-started rest (raising lr for the whole model costs the warm
    # start). At 10 the default preset's gate still stayed shut (BENCHMARKS.md, "What the mapper saw").
    bev_lr_scale: float = 1.0
    # One thread: the preset is timed on a 2-core machine that also trains the map model.
    num_threads: int = 1

    def __post_init__(self):
        if self.epochs < 1 or self.batch_size < 1 or self.lr <= 0 or self.num_threads < 1:
            raise ValueError("forecast_train: epochs, batch_size, num_threads must be >= 1 and lr > 0")
        if not (math.isfinite(self.bev_lr_scale) and self.bev_lr_scale > 0):
            raise ValueError(f"forecast_train: bev_lr_scale must be a finite number > 0, got {self.bev_lr_scale}")
        if not 0.0 <= self.mirror_prob <= 1.0:
            raise ValueError(f"forecast_train: mirror_prob must be in [0, 1], got {self.mirror_prob}")
        if self.keep not in KEEP_CHOICES:
            raise ValueError(f"forecast_train: keep must be one of {', '.join(KEEP_CHOICES)}, got {self.keep!r}")


def collate_for(model: Forecaster, samples: Sequence[ForecastSample], data_config: ForecastDataConfig,
                with_future: bool = True) -> dict[str, torch.Tensor]:
    c = model.config
    if model.use_map:
        for sample in samples:
            check_classes(sample.ego_map, c)   # a transform keeps the classes
    if model.use_bev and any(s.bev is None or s.bev.shape != (len(c.bev_points), c.bev_channels) for s in samples):
        raise ValueError(f"this forecaster reads the mapper's BEV features, {c.bev_channels} channels at "
                         f"{len(c.bev_points)} points a sample (forecasting/bev_tokens.py); its samples lack them "
                         f"or have another shape")
    batch = collate(samples, data_config.max_neighbors, c.max_polylines, c.polyline_points, with_future,
                    forward_classes=c.forward_classes, bev_points=c.bev_points if model.use_bev else None,
                    window_sides=c.window_sides)
    if not model.use_map:
        batch.pop("map", None)
        batch.pop("map_valid", None)
    elif "map" not in batch:
        raise ValueError("this model was trained with a map; its samples need a map source other than 'none'")
    return batch


@torch.inference_mode()
def predict_batch(model: Forecaster, batch: dict[str, torch.Tensor], batch_size: int = INFERENCE_BATCH):
    """-> (trajectories [M, K, F, 2], probabilities [M, K]) as numpy, agent frame.

    The batch is cut into parts of ``batch_size`` samples, each one forward pass. On the CPU
    with n > 1 threads, n parts run at a time, each on one thread of its own: a part's small
    operators split badly across threads (and wait on each other when the machine is shared),
    while whole parts do not wait at all. The parts are the same either way, and so are the
    numbers (``_runs_alone``).
    """
    model.eval()
    _keep_freed_memory()
    count, k = batch["history"].shape[0], model.config.num_modes
    parts = [{key: value[start:start + batch_size] for key, value in batch.items()}
             for start in range(0, count, batch_size)]
    threads = torch.get_num_threads()
    alone = [part for part in parts if _runs_alone(model, part)]
    results: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    try:
        if threads > 1 and len(alone) > 1 and batch["history"].device.type == "cpu":
            def one_thread(part):
                torch.set_num_threads(1)            # this worker thread's OpenMP and MKL threads only
                with torch.inference_mode():
                    return _modes_numpy(model, part, k)

            with ThreadPoolExecutor(min(threads, len(alone))) as pool:
                results = dict(zip(map(id, alone), pool.map(one_thread, alone)))
        # The other parts run on one thread too, so that the numbers do not follow the thread count
        # (a run that trained first, at forecast_train.num_threads, and one with shipped models
        # differed in the 7th digit of minFDE).
        torch.set_num_threads(1)
        out = [results[id(part)] if id(part) in results else _modes_numpy(model, part, k) for part in parts]
    finally:
        torch.set_num_threads(threads)      # the default that new threads start with
    return (np.concatenate([t for t, _ in out]).astype(np.float64),
            np.concatenate([p for _, p in out]).astype(np.float64))


# glibc's malloc settings for inference (_keep_freed_memory): blocks up to this size come from
# the heap (32 MB, the most its adaptive setting reaches), and up to this much freed memory stays
# with the process.
_MALLOC_MMAP_THRESHOLD = 32 << 20
_MALLOC_TRIM_THRESHOLD = 128 << 20


@functools.cache
def _keep_freed_memory() -> None:
    """Have glibc reuse freed memory for the tensors of the next forward pass (process-wide, once).

    A forward pass allocates and frees tensors of a few MB each. By default glibc maps many of
    them fresh from the OS and hands them back when freed (its thresholds adapt only slowly, and
    per thread heap), so every pass page-faults them in again: 10,000 faults a pass on one
    thread, 55,000 on two worker threads, a tenth of the time and more. With the block size up
    to which it serves from its heaps (M_MMAP_THRESHOLD) and the freed memory it keeps
    (M_TRIM_THRESHOLD) set where its adaptive rule would end up, a pass takes a few hundred.
    The numbers do not change; the process may keep up to ``_MALLOC_TRIM_THRESHOLD`` of freed
    memory per heap. A no-op off glibc.
    """
    if not sys.platform.startswith("linux"):
        return
    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:
        return
    mallopt = getattr(libc, "mallopt", None)
    if mallopt is not None:
        mallopt(-3, _MALLOC_MMAP_THRESHOLD)       # M_MMAP_THRESHOLD
        mallopt(-1, _MALLOC_TRIM_THRESHOLD)       # M_TRIM_THRESHOLD


def _runs_alone(model: Forecaster, part: dict[str, torch.Tensor]) -> bool:
    """Whether ``part`` gives the same numbers on one thread as on several: every matrix product in
    it has at least ``MIN_GEMM_ROWS`` rows (below, MKL's kernels differ between one thread and two):
    enough samples for every per-sample product, and no map product of a single polyline."""
    if part["history"].shape[0] < MIN_GEMM_ROWS:
        return False
    if not model.use_map:
        return True
    vertex_rows = int(part["map_valid"].sum()) * part["map"].shape[2]
    return vertex_rows == 0 or vertex_rows >= MIN_GEMM_ROWS


def _modes_numpy(model: Forecaster, part: dict[str, torch.Tensor], k: int) -> tuple[np.ndarray, np.ndarray]:
    trajectories, probabilities = model.modes(part, k)
    return trajectories.cpu().numpy(), probabilities.cpu().numpy()


def evaluate(model: Forecaster, batch: dict[str, torch.Tensor]) -> dict[str, float]:
    trajs, probs = predict_batch(model, batch)
    return forecast_metrics(trajs, probs, batch["future"].cpu().numpy())


def _meta(model: Forecaster, data_config: ForecastDataConfig, map_source: str, init_from: str | None,
          bev_weights: str | None) -> dict:
    return {"model_config": asdict(model.config), "data_config": asdict(data_config), "use_map": model.use_map,
            "use_bev": model.use_bev, "bev_weights": bev_weights, "map_source": map_source,
            "history_steps": model.history_steps, "future_steps": model.future_steps, "init_from": init_from}


def _parameter_groups(model: Forecaster, train_config: ForecastTrainConfig) -> list[dict]:
    """AdamW's parameter groups: one, or, with ``bev_lr_scale`` != 1, the BEV branch's parameters
    in a second group at ``lr x bev_lr_scale`` (the cosine schedule scales both alike)."""
    if train_config.bev_lr_scale == 1.0 or not model.use_bev:
        return [{"params": list(model.parameters())}]
    named = list(model.named_parameters())
    return [{"params": [p for name, p in named if not name.startswith("bev_")]},
            {"params": [p for name, p in named if name.startswith("bev_")],
             "lr": train_config.lr * train_config.bev_lr_scale}]


def _initial_weights(path: str | Path, model: Forecaster) -> dict:
    """The state dict of ``path``, refused unless it was trained as the same model, or as the same
    model without the BEV attention (whose parameters, all ``bev_*``, then start from ``model``'s own)."""
    payload = checkpoint.load(path)
    meta = payload["meta"]
    init_bev = meta.get("use_bev", False)
    adds_bev = model.use_bev and not init_bev   # the branch starts from the model's own weights
    # The BEV fields describe a branch that one of the two lacks unless both have it; a field the
    # checkpoint predates takes its default, the behaviour models had before the field existed.
    ignored = () if model.use_bev and init_bev else BEV_BRANCH_FIELDS
    defaults = asdict(ForecastModelConfig())
    recorded = {k: v for k, v in {**defaults, **(meta.get("model_config") or {})}.items() if k not in ignored}
    wanted = {k: v for k, v in asdict(model.config).items() if k not in ignored}
    same = (json.loads(json.dumps(recorded)) == json.loads(json.dumps(wanted)) and meta.get("use_map") == model.use_map
            and (init_bev == model.use_bev or adds_bev)
            and (meta.get("history_steps"), meta.get("future_steps")) == (model.history_steps, model.future_steps))
    if not same:
        raise ValueError(f"{path}: --init-from needs a forecaster with this run's [forecast_model], history and "
                         f"future steps, and map use (it has use_map={meta.get('use_map')}, use_bev={init_bev})")
    weights = payload["model"]
    if adds_bev:
        weights = {**{k: v for k, v in model.state_dict().items() if k.startswith("bev_")}, **weights}
    return weights


def train(train_samples: Sequence[ForecastSample], val_samples: Sequence[ForecastSample],
          model_config: ForecastModelConfig, train_config: ForecastTrainConfig, data_config: ForecastDataConfig,
          out_dir: str | Path, map_source: str, seed: int = 0, resume: bool = False,
          progress: bool = True, init_from: str | Path | None = None, device: torch.device | str = "cpu",
          bev_weights: str | None = None) -> dict:
    """Train (or resume) and return ``{"epochs": n, "best": {...val metrics...}, "last": {...}}``.

    ``init_from`` starts a fresh run from another forecaster's weights and RTS regions (a
    ``model.pt`` with the same model config and steps, e.g. a GT-map model for a predicted-map
    one); a resumed run continues from its own checkpoint instead. ``device`` is where the
    model trains (``vmn.device``): the encoded samples move there once, whole; the batch order
    and mirror draws stay on the CPU's generator, so they are the same on any device.
    """
    if not train_samples or not val_samples:
        raise ValueError(f"training needs samples: got {len(train_samples)} train and {len(val_samples)} val")
    out_dir = Path(out_dir)
    rank, world = rank_and_world()
    device = training_device(device, world)
    torch.set_num_threads(train_config.num_threads)
    torch.manual_seed(seed)
    if reads_bev(map_source) != (bev_weights is not None):
        raise ValueError(f"map source {map_source!r}: " + ("needs BEV features" if reads_bev(map_source)
                                                            else "reads no BEV features"))
    model = build(model_config, data_config.history_steps, data_config.future_steps, reads_vector_map(map_source),
                  reads_bev(map_source)).to(device)
    optimizer = torch.optim.AdamW(_parameter_groups(model, train_config), lr=train_config.lr,
                                  weight_decay=train_config.weight_decay)
    batches_per_epoch = math.ceil(len(train_samples) / train_config.batch_size)
    total_steps = train_config.epochs * len(deal(range(batches_per_epoch), rank, world))   # this rank's steps
    floor = train_config.min_lr_fraction
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda step: floor + (1 - floor) * 0.5 * (1 + math.cos(math.pi * min(step / total_steps, 1.0))))

    start_epoch, best, last = 0, {"minFDE": float("inf")}, {}
    resume_path = out_dir / "checkpoint.pt"
    started_from = None   # the file hash of the init_from model, kept in the meta of every file written
    if resume and resume_path.is_file():
        state = checkpoint.load(resume_path)
        if state.get("train_config") != asdict(train_config) or state["meta"]["map_source"] != map_source:
            raise ValueError(f"{resume_path}: was written with another [forecast_train] table or map source; "
                             "resume with the same settings (the learning-rate schedule depends on them)")
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        torch.set_rng_state(state["torch_rng"])
        restore_cuda_rng(state, device)
        start_epoch, best, last = state["epoch"], dict(state["best"]), dict(state["last"])
        started_from = state["meta"].get("init_from")
    elif init_from is not None:
        model.load_state_dict(_initial_weights(init_from, model))
        started_from = file_hash(init_from)
    else:
        endpoints = np.stack([s.future[-1] for s in train_samples])
        if train_config.mirror_prob > 0:  # the regions cover the mirrored endpoints too
            endpoints = np.concatenate([endpoints, endpoints * [1.0, -1.0]])
        centers = fit_region_centers(endpoints, model_config.num_regions, seed)
        model.region_centers.copy_(torch.from_numpy(centers).float())

    train_batch = {key: value.to(device) for key, value in collate_for(model, train_samples, data_config).items()}
    val_batch = {key: value.to(device) for key, value in collate_for(model, val_samples, data_config).items()}
    regions = assign_regions(train_batch["future"][:, -1], model.region_centers)
    meta = _meta(model, data_config, map_source, started_from, bev_weights)
    log_path = out_dir / "log.jsonl"
    out_dir.mkdir(parents=True, exist_ok=True)
    if start_epoch == 0 and rank == 0:
        log_path.write_text("", encoding="utf-8")
    wrapped = DistributedDataParallel(model) if world > 1 else model

    for epoch in range(start_epoch, train_config.epochs):
        model.train()
        draws = torch.Generator().manual_seed(seed * 100_003 + epoch)
        order = torch.randperm(len(train_samples), generator=draws)
        batches = deal(order.split(train_config.batch_size), rank, world)
        losses = []
        bar = tqdm(batches, desc=f"epoch {epoch + 1}/{train_config.epochs}", disable=not progress or rank != 0,
                   leave=False)
        for index in bar:
            index = index.to(device)
            batch, batch_regions = index_batch(train_batch, index), regions[index]
            # Each rank draws its batches' flips from the same stream: a flip is still independent
            # of the sample it lands on, which is all that mirroring needs.
            if train_config.mirror_prob > 0:
                flips = torch.rand(len(index), generator=draws) < train_config.mirror_prob
                batch = mirrored(batch, flips.to(device))
                batch_regions = assign_regions(batch["future"][:, -1], model.region_centers)
            trajectories, logits = wrapped(batch)
            loss, parts = rts_loss(trajectories, logits, batch["future"], batch_regions,
                                   model_config.proposals_per_region, train_config.confidence_weight)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), train_config.grad_clip)
            optimizer.step()
            scheduler.step()
            losses.append(loss.item())
            bar.set_postfix(loss=f"{np.mean(losses[-20:]):.3f}")
        if rank != 0:
            continue
        last = {**evaluate(model, val_batch), "epoch": epoch + 1, "train_loss": float(np.mean(losses))}
        if progress:
            tqdm.write(f"epoch {epoch + 1}: loss {last['train_loss']:.3f}  val minADE {last['minADE']:.3f} "
                       f"minFDE {last['minFDE']:.3f} MR {last['MR']:.3f}")
        improved = last["minFDE"] < best["minFDE"]
        if improved:
            best = dict(last)
        if improved if train_config.keep == "best_val" else epoch + 1 == train_config.epochs:
            checkpoint.save(out_dir / "model.pt", {"meta": meta, "model": to_cpu(model.state_dict()),
                                                   "metrics": dict(last)})
        checkpoint.save(resume_path, {
            "meta": meta, "model": to_cpu(model.state_dict()), "optimizer": to_cpu(optimizer.state_dict()),
            "scheduler": scheduler.state_dict(), "epoch": epoch + 1, "best": best, "last": last,
            "torch_rng": torch.get_rng_state(), "train_config": asdict(train_config), **cuda_rng_state(device),
        })
        with log_path.open("a", encoding="utf-8") as handle:
            handle.write(json.dumps(last) + "\n")
    if world > 1:
        dist.barrier()   # model.pt is on disk before any rank goes on to read it
    return {"epochs": train_config.epochs, "best": best, "last": last, "world_size": world}
