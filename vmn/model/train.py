"""The training loop: AdamW, linear warm-up, step decay, gradient clipping, periodic
validation, atomic checkpoints, ``resume``, the two-stage schedule and DDP.

Stage 1 (``epochs``) trains everything with teacher forcing on ground-truth
keypoints; stage 2 (``finetune_epochs``) fine-tunes the generator alone on the
detector's matched predicted keypoints; stage 3 (``generator_epochs``) trains the
generator alone on true keypoints over the training frames' cached BEV features
(``vmn/model/bev_features.py``; given, or written into ``out_dir/bev-train`` by the model as it
stands when stage 3 begins), no encoder pass. Under ``torchrun`` (WORLD_SIZE > 1) each
process trains on its shard of every epoch's batches with DistributedDataParallel
(gloo on CPU); rank 0 writes the checkpoints.
"""
from __future__ import annotations

import hashlib
import json
import math
import os
from pathlib import Path
from typing import Callable, Sequence

import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader
from tqdm import tqdm

from vmn.device import cuda_rng_state, restore_cuda_rng, to_cpu, training_device
from vmn.distributed import deal, rank_and_world
from vmn.model.bev_features import BevFeatureError, BevFeatures, export_features, position_key
from vmn.model.checkpoint import load_checkpoint, model_from_state, save_checkpoint
from vmn.model.config import MapModelConfig, MapTrainConfig, to_dict, without_warm_start_fields
from vmn.model.config import model_config as parse_model_config
from vmn.model.predict import evaluate_model
from vmn.model.vectormapnet import VectorMapNet
from vmn.types import Frame

#: Where stage 3 writes the training frames' BEV features when it is given none.
BEV_FEATURE_DIR = "bev-train"


def learning_rate(config: MapTrainConfig, step: int, steps_per_epoch: int) -> float:
    """Linear warm-up over ``warmup_steps``, then x ``decay_factor`` at each decay epoch (fractions of
    an epoch allowed, so that a one-epoch warm restart can still end at the lower rate)."""
    warm = min(1.0, (step + 1) / max(config.warmup_steps, 1))
    decays = sum(step >= epoch * steps_per_epoch for epoch in config.decay_epochs)
    return config.lr * warm * config.decay_factor ** decays


def epoch_batches(n: int, config: MapTrainConfig, seed: int, epoch: int, rank: int, world: int) -> list[list[int]]:
    """This rank's batches of one epoch: a seeded shuffle, cut into batches, dealt round-robin."""
    order = torch.randperm(n, generator=torch.Generator().manual_seed(seed * 100003 + epoch)).tolist()
    return deal([order[i: i + config.batch_size] for i in range(0, n, config.batch_size)], rank, world)


def stage_of(config: MapTrainConfig, epoch: int) -> int:
    """The stage (1, 2 or 3) that trains epoch ``epoch`` (0-based) of the schedule."""
    if epoch < config.epochs:
        return 1
    return 2 if epoch < config.epochs + config.finetune_epochs else 3


def _set_stage(model: VectorMapNet, stage: int) -> None:
    """Stages 2 and 3 freeze the BEV extractor and the detector (weights and BatchNorm statistics)."""
    model.train()
    for module in (model.bev, model.detector):
        module.requires_grad_(stage == 1)
        if stage != 1:
            module.eval()


class CachedBevTargets:
    """Stage 3's training set: the frames' targets, encoded once, beside their cached BEV features.
    ``batch(indices)`` -> (bev [B, d, H, W], targets). ``by_position``: the features are filed
    under ``position_key`` (``export_features``), else under the frames' ids (``predict-map``)."""

    def __init__(self, model: VectorMapNet, frames: Sequence[Frame], features: BevFeatures, progress: bool,
                 by_position: bool = False):
        features.check_model(model)
        self.features = features
        self.keys, self.targets = [], []   # each frame's key in ``features``
        for i in tqdm(range(len(frames)), desc="stage 3 targets", disable=not progress, leave=False):
            frame = frames[i]
            self.keys.append(position_key(i, frame.frame_id) if by_position else frame.frame_id)
            self.targets.append(model.encoder.targets(frame))
        missing = [key for key in self.keys if key not in features]
        if missing:
            raise BevFeatureError(f"{features.folder}: no BEV features for {len(missing)} of the "
                                  f"{len(self.keys)} training frames (e.g. {missing[0]})")

    def batch(self, indices: list[int]) -> tuple[torch.Tensor, list]:
        return self.features.features([self.keys[i] for i in indices]), [self.targets[i] for i in indices]


def train(model_config: MapModelConfig, train_config: MapTrainConfig, train_frames: Sequence[Frame],
          val_frames: Sequence[Frame], out_dir: str | os.PathLike, seed: int = 0, resume: bool = False,
          progress: bool = True, log: Callable[[str], None] = print,
          stop_after_epochs: int | None = None, card: dict | None = None,
          init_from: str | os.PathLike | None = None, device: torch.device | str = "cpu",
          bev_features: BevFeatures | None = None) -> dict:
    """Train and return the summary written to ``out_dir/map.json`` (config, history, final metrics).

    Writes ``out_dir/last.pt`` (full training state, after every ``checkpoint_every`` epochs)
    and, once the schedule is complete, ``out_dir/map.pt`` (the final weights), each with a JSON
    card beside it. ``stop_after_epochs`` ends this call early (a time-boxed chunk of a long run
    on a shared CPU); ``resume=True`` continues from ``last.pt`` exactly where it stopped.
    ``card`` adds entries (e.g. the data manifest hash) to the JSON cards. ``init_from`` starts
    a fresh schedule (new optimizer, warm-up, decays) from a finished ``map.pt`` of the same
    ``[map_model]``: a warm restart, recorded in the cards as ``init_from`` with that model's history.
    ``device`` is where the model trains (``vmn.device``); frames are encoded on the CPU and each
    batch is moved there. Checkpoints hold CPU tensors whatever the device. ``bev_features``:
    the training frames' cached BEV features, which stage 3 (``generator_epochs``) reads; without
    them stage 3 first writes its own (``BEV_FEATURE_DIR`` in ``out_dir``, kept for ``resume``).
    """
    if len(train_frames) == 0:
        raise ValueError("train_frames: the training split is empty")
    out_dir = Path(out_dir)
    rank, world = rank_and_world()
    device = training_device(device, world)
    config = {"map_model": to_dict(model_config), "map_train": to_dict(train_config)}
    torch.manual_seed(seed)
    model = VectorMapNet(model_config).to(device)
    optimizer = torch.optim.AdamW(model.parameters(), lr=train_config.lr, weight_decay=train_config.weight_decay)
    start_epoch, step, history, schedule_changes, warm_start = 0, 0, [], [], None
    last_path = out_dir / "last.pt"
    if resume and last_path.is_file():
        state = load_checkpoint(last_path)
        if state["config"] != config:
            _check_schedule_change(state, config, train_config, len(train_frames), seed, world, last_path)
            schedule_changes = list(state.get("schedule_changes", [])) + [
                {"at_epoch": state["epoch"], "from": state["config"]["map_train"], "to": config["map_train"]}]
            log(f"resuming with a changed schedule at epoch {state['epoch']}: the steps already taken are "
                f"those the new schedule takes")
        else:
            schedule_changes = list(state.get("schedule_changes", []))
        model = model_from_state(state, str(last_path)).to(device)
        optimizer = torch.optim.AdamW(model.parameters(), lr=train_config.lr,
                                      weight_decay=train_config.weight_decay)
        optimizer.load_state_dict(state["optimizer"])
        start_epoch, step, history = state["epoch"], state["step"], list(state["history"])
        warm_start = state.get("init_from")
        torch.set_rng_state(state["rng"])
        restore_cuda_rng(state, device)
        log(f"resumed from {last_path} at epoch {start_epoch}")
    else:
        if resume:
            log(f"no {last_path} to resume from: starting afresh")
        if init_from is not None:
            warm_start = _load_init(model, init_from, config["map_model"])
            log(f"initialised from {init_from} ({len(warm_start['history'])} epochs of training)")
    if warm_start is not None:
        card = {**(card or {}), "init_from": warm_start}
    total_epochs = train_config.epochs + train_config.finetune_epochs + train_config.generator_epochs
    cached = None
    steps_per_epoch = len(epoch_batches(len(train_frames), train_config, seed, 0, rank, world))
    wrapped, wrapped_stage = model, None
    end_epoch = total_epochs if stop_after_epochs is None else min(total_epochs, start_epoch + stop_after_epochs)
    for epoch in range(start_epoch, end_epoch):
        stage = stage_of(train_config, epoch)
        if stage == 3 and world > 1:
            raise ValueError("map_train.generator_epochs: stage 3 trains in one process (no torchrun)")
        if stage == 3 and cached is None:
            exported = bev_features is None
            if exported:
                log(f"stage 3: the training frames' BEV features in {out_dir / BEV_FEATURE_DIR} "
                    f"(written now unless this extractor's are there)")
                bev_features = export_features(model, train_frames, out_dir / BEV_FEATURE_DIR,
                                               train_config.batch_size, progress and rank == 0)
            cached = CachedBevTargets(model, train_frames, bev_features, progress and rank == 0, by_position=exported)
        _set_stage(model, stage)
        if world > 1 and wrapped_stage != stage:
            wrapped, wrapped_stage = DistributedDataParallel(model), stage
        batches = epoch_batches(len(train_frames), train_config, seed, epoch, rank, world)
        if stage == 3:
            loader = (cached.batch(indices) for indices in batches)
        else:
            loader = DataLoader(train_frames, batch_sampler=batches, collate_fn=model.encoder,
                                num_workers=train_config.num_workers)
        bar = tqdm(loader, desc=f"epoch {epoch + 1}/{total_epochs} (stage {stage})", total=len(batches),
                   disable=not progress or rank != 0, leave=False)
        sums: dict[str, float] = {}
        for batch in bar:
            for group in optimizer.param_groups:
                group["lr"] = learning_rate(train_config, step, steps_per_epoch)
            if stage == 3:
                bev, targets = batch
                loss = model.generation_loss(bev.to(device), [t.to(device) for t in targets])
                terms = {"gen": loss.item()}
            else:
                loss, terms = wrapped(batch.to(device), stage, train_config.finetune_keypoint_gate)
            if not math.isfinite(loss.item()):
                raise FloatingPointError(f"epoch {epoch + 1} step {step}: loss is {loss.item()} ({terms})")
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), train_config.grad_clip)
            optimizer.step()
            step += 1
            terms["loss"] = loss.item()
            for name, value in terms.items():
                sums[name] = sums.get(name, 0.0) + value
            bar.set_postfix({k: f"{v:.3f}" for k, v in terms.items()})
        record = {"epoch": epoch + 1, "stage": stage, "step": step,
                  "train": {k: v / max(len(batches), 1) for k, v in sums.items()}}
        last_epoch = epoch + 1 == end_epoch
        if rank == 0 and val_frames and train_config.val_every and ((epoch + 1) % train_config.val_every == 0
                                                                   or last_epoch):
            record["val"] = evaluate_model(model, val_frames, train_config.batch_size)
            _set_stage(model, stage)
        history.append(record)
        if rank == 0:
            log(_summary_line(record))
            if (epoch + 1) % train_config.checkpoint_every == 0 or last_epoch:
                state = {"config": config, "model": to_cpu(model.state_dict()),
                         "optimizer": to_cpu(optimizer.state_dict()),
                         "epoch": epoch + 1, "step": step, "rng": torch.get_rng_state(), "history": history,
                         "schedule_changes": schedule_changes, "init_from": warm_start,
                         **cuda_rng_state(device)}
                save_checkpoint(last_path, state, {**(card or {}), "config": config, "seed": seed,
                                                   "history": history, "schedule_changes": schedule_changes})
    summary = {**(card or {}), "config": config, "seed": seed, "history": history,
               "schedule_changes": schedule_changes,
               "final": history[-1] if history else None, "world_size": world, "device": device.type,
               "complete": len(history) == total_epochs}
    if rank == 0 and summary["complete"]:
        save_checkpoint(out_dir / "map.pt", {"config": config, "model": to_cpu(model.state_dict())}, summary)
    if world > 1:
        dist.barrier()
    return summary


def _load_init(model: VectorMapNet, path: str | os.PathLike, model_table: dict) -> dict:
    """Load a finished model's weights into ``model``; return its provenance for the cards."""
    state = load_checkpoint(path)
    its_table = to_dict(parse_model_config(state["config"].get("map_model")))   # a field it predates: its default
    if without_warm_start_fields(its_table) != without_warm_start_fields(model_table):
        raise ValueError(f"{path}: --init-from needs a model trained with the same [map_model] as this run "
                         f"(only inference settings, dropout, vertex noise and the generator's box sampling "
                         f"may differ)")
    model.load_state_dict(model_from_state(state, str(path)).state_dict())
    card_path = Path(path).with_suffix(".json")
    earlier = json.loads(card_path.read_text()) if card_path.is_file() else {}
    # A training run's card calls its epochs "history"; a shipped card (scripts/ship_checkpoints.py) "training".
    return {"checkpoint": str(path), "sha256": hashlib.sha256(Path(path).read_bytes()).hexdigest(),
            "config": state["config"], "history": earlier.get("history", earlier.get("training", [])),
            "command": earlier.get("command"), "test_metrics": earlier.get("test_metrics"),
            "init_from": earlier.get("init_from")}


#: [map_train] fields that may change on --resume: they shape the rest of the schedule, and
#: _check_schedule_change verifies that the steps already taken are unaffected.
SCHEDULE_FIELDS = ("epochs", "finetune_epochs", "generator_epochs", "decay_epochs", "val_every", "checkpoint_every")


def _check_schedule_change(state: dict, config: dict, new: MapTrainConfig, num_frames: int, seed: int,
                           world: int, path: Path) -> None:
    """Allow resuming with a shortened or lengthened schedule only when the run so far is exactly
    what a fresh run with the new schedule would have done: same model, same training fields
    outside ``SCHEDULE_FIELDS``, the same stage for every finished epoch and the same learning
    rate at every step taken."""
    from vmn.model.config import train_config

    old = train_config(state["config"]["map_train"])
    if state["config"]["map_model"] != config["map_model"]:
        raise ValueError(f"{path}: --resume with a different [map_model] than the checkpoint was trained with")
    changed = sorted(k for k, v in to_dict(new).items() if to_dict(old)[k] != v and k not in SCHEDULE_FIELDS)
    if changed:
        raise ValueError(f"{path}: --resume with different [map_train] {', '.join(changed)} than the checkpoint "
                         f"was trained with (only {', '.join(SCHEDULE_FIELDS)} may change)")
    done = state["epoch"]
    if done > new.epochs + new.finetune_epochs + new.generator_epochs:
        raise ValueError(f"{path}: the checkpoint has {done} epochs, more than the new schedule's "
                         f"{new.epochs + new.finetune_epochs + new.generator_epochs}")
    if any(stage_of(old, epoch) != stage_of(new, epoch) for epoch in range(done)):
        raise ValueError(f"{path}: the new schedule would have trained the finished epochs in another stage")
    steps_per_epoch = len(epoch_batches(num_frames, new, seed, 0, 0, world))
    if any(learning_rate(old, s, steps_per_epoch) != learning_rate(new, s, steps_per_epoch)
           for s in range(state["step"])):
        raise ValueError(f"{path}: the new schedule would have used other learning rates for the steps "
                         f"already taken (e.g. a decay epoch moved before epoch {done})")


def _summary_line(record: dict) -> str:
    parts = [f"epoch {record['epoch']} (stage {record['stage']})"]
    parts += [f"{k}={v:.4f}" for k, v in record["train"].items()]
    for k, v in record.get("val", {}).items():
        if isinstance(v, (int, float)):
            parts.append(f"val_{k}={v:.4f}")
    return " ".join(parts)
