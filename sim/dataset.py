"""Dataset generation: scenes -> shards -> manifest (``vmnbench generate``).

One shard is one scene (its arrays made by ``sim.scene.generate_scene``), written to a
temporary file beside ``<split>/<scene id>.npz`` and renamed when complete, so a shard on disk
is always whole. Each scene draws everything from its own seed, ``SeedSequence([seed, scene
index])``: the bytes of a shard do not depend on which worker wrote it or on what was generated
before it, so ``--workers 2`` equals ``--workers 1`` and a resumed run equals an uninterrupted
one. ``manifest.json`` (written last, atomically) lists every shard with its
sha256. The format is documented in ``vmn/datasets/synthetic.py``.

A rerun keeps the shards on disk that are whole and this dataset's, and rebuilds the others
in place (same seed, so the same bytes): a shard the manifest lists must have the listed
size and sha256; one it does not list yet (an unfinished run) must be a zip whose members
pass their CRC check and whose ``meta`` names its scene id, scene index, seed and format
version. A shard of the same scene made with another config passes that second check: only
the manifest's hash tells them apart.

Scenes are computed under a fixed SIMD dispatch (``sim/dispatch.py``), so a shard's bytes do
not depend on the kind of x86-64 CPU either: ``vmnbench`` runs under it, and
``generate_dataset`` called from another process generates in workers started under it
(``sim.scene.generate_scene`` computes in its caller's process, with that process's dispatch).

Python API for other packages' tests::

    from sim.dataset import generate_dataset, quick_config
    manifest = generate_dataset(quick_config(), tmp_path)   # a tiny dataset in seconds
"""
from __future__ import annotations

import io
import json
import time
import tomllib
import zipfile
from dataclasses import asdict
from pathlib import Path
from typing import Sequence

import numpy as np

from sim import dispatch
from sim.config import DataConfig, SensorConfig, data_config, sensor_config
from sim.scene import generate_scene
from vmn import parallel
from vmn.datasets.synthetic import (
    DAMAGED_ON_OPENING,
    FORMAT_VERSION,
    SHARD_KEYS,
    SPLITS,
    read_manifest,
    shard_difference,
    shard_meta,
    shard_sha256,
)
from vmn.io import atomic_output
from vmn.shards import shard_items

REPO_ROOT = Path(__file__).resolve().parent.parent
STAGES = ("road", "simulation", "map", "lidar", "camera", "write")


def quick_config() -> dict:
    """The ``configs/quick.toml`` preset as a dict (for tests that need a tiny dataset)."""
    return tomllib.loads((REPO_ROOT / "configs" / "quick.toml").read_text(encoding="utf-8"))


def scene_plan(cfg: DataConfig) -> list[tuple[str, str, int]]:
    """(split, scene id, scene index) for every scene; splits are contiguous index ranges."""
    plan, index = [], 0
    for split, count in zip(SPLITS, (cfg.train_scenes, cfg.val_scenes, cfg.test_scenes)):
        for _ in range(count):
            plan.append((split, f"scene-{index:04d}", index))
            index += 1
    return plan



def write_shard(path: Path, arrays: dict[str, np.ndarray], compress: bool) -> None:
    """A zip of .npy members with fixed timestamps (same arrays -> same bytes), written then renamed.

    The temporary file's name is unique (``vmn.io.atomic_output``): two runs into one folder may
    write the same scene at once, and a shared name let one rename the file the other was writing."""
    method = zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED
    with atomic_output(path, "wb") as handle, \
            zipfile.ZipFile(handle, "w", compression=method, compresslevel=1 if compress else None) as archive:
        for name in sorted(arrays):
            buffer = io.BytesIO()
            np.lib.format.write_array(buffer, np.ascontiguousarray(arrays[name]), allow_pickle=False)
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = method
            archive.writestr(info, buffer.getvalue())


def _resolved(config: dict | None) -> tuple[DataConfig, SensorConfig]:
    return data_config(config), sensor_config(config)


def _job(args) -> tuple[str, dict]:
    dispatch.warn_if_unpinned()
    split, scene_id, index, seed, config, out_dir = args
    cfg, sensors = _resolved(config)
    timings: dict = {}
    arrays = generate_scene(index, seed, cfg, sensors, timings)
    start = time.perf_counter()
    write_shard(Path(out_dir) / split / f"{scene_id}.npz", arrays, cfg.shard_compress)
    timings["write"] = time.perf_counter() - start
    timings["frames"] = len(arrays["timestamps"])
    return scene_id, timings


def _scene_task(_state, job) -> tuple[str, dict]:
    return _job(job)


def generate_dataset(config: dict | None, out_dir: str | Path, seed: int = 0, workers: int = 1,
                     progress=None, shard: tuple[int, int] | None = None,
                     splits: Sequence[str] = SPLITS) -> dict | None:
    """Generate (or finish generating) a dataset; returns the manifest.

    ``config`` holds the ``data`` and ``sensors`` tables (other tables are ignored).
    Shards already on disk are kept: a killed run resumes where it stopped. A
    directory generated with another config or seed is refused. With ``shard = (i, N)``
    only every N-th scene of the plan, from the i-th, is generated (``vmn/shards.py``);
    the manifest is written once every scene is on disk, else None is returned.

    ``splits`` generates only those splits' scenes (the benchmark with shipped checkpoints
    needs the test split alone). Scene indices do not change, so a test split made alone
    is the test split of the whole dataset. The manifest lists every split whose scenes are
    all on disk; one missing a split names the splits it has in ``generated_splits``, and
    running again with more splits completes it.

    In a process not started under the fixed SIMD dispatch (not ``vmnbench``'s), the scenes are
    made by ``workers`` spawned processes that are (``sim/dispatch.py``): the same bytes. Under the
    Ray executor (``vmn.parallel.use_executor``) and ``workers`` > 1 the scenes are Ray tasks
    started under it.
    """

    out_dir = Path(out_dir)
    cfg, sensors = _resolved(config)
    resolved = {"data": asdict(cfg), "sensors": asdict(sensors)}
    out_dir.mkdir(parents=True, exist_ok=True)
    # The kernels too: fixed and native ones make other scenes (sim/dispatch.py).
    request = {"format_version": FORMAT_VERSION, "seed": seed, "config": resolved, "kernels": dispatch.kernels()}
    request_path = out_dir / "generate.json"
    if request_path.exists():
        previous = json.loads(request_path.read_text(encoding="utf-8"))
        if previous != json.loads(json.dumps(request)):
            raise ValueError(f"{out_dir}: holds a dataset generated with another config, seed or kernels "
                             "(sim/dispatch.py); use a fresh --out directory")
    else:
        _atomic_write(request_path, json.dumps(request, indent=2, sort_keys=True) + "\n")
    unknown = sorted(set(splits) - set(SPLITS))
    if unknown or not splits:
        raise ValueError(f"splits: expected some of {', '.join(SPLITS)}, got {list(splits)}")
    plan = scene_plan(cfg)
    requested = [item for item in plan if item[0] in splits]
    listed = _listed_shards(out_dir, request)
    pending, rebuilt = [], {}
    owned = shard_items(requested, shard)
    for split, scene_id, index in owned:
        file = f"{split}/{scene_id}.npz"
        if (out_dir / file).exists():
            problem = _shard_problem(out_dir / file, listed.get(file), scene_id, index, seed)
            if problem is None:
                continue
            rebuilt[file] = problem
        pending.append((split, scene_id, index, seed, resolved, str(out_dir.resolve())))
    totals: dict = {}
    if workers > 1 and len(pending) > 1 and parallel.current_executor().kind == "ray":
        # Ray tasks (vmn/ray_executor.py), each process started under the fixed dispatch where it
        # applies, whatever the node's environment: the scenes of the local pools, byte for byte.
        env = dispatch.settings() if dispatch.applies() else None
        for scene_id, timings in parallel.imap(_scene_task, None, pending, workers, env=env):
            _accumulate(totals, timings, progress, scene_id)
    elif pending and dispatch.applies() and not dispatch.process_is_pinned():
        # This process's numpy follows the CPU (a caller's process, not `vmnbench`'s): the
        # scenes come from workers started under the fixed dispatch (sim/dispatch.py).
        with dispatch.pinned_pool(min(workers, len(pending))) as pool:
            for scene_id, timings in pool.imap_unordered(_job, pending):
                _accumulate(totals, timings, progress, scene_id)
    elif workers > 1 and len(pending) > 1:
        import multiprocessing

        with multiprocessing.Pool(workers) as pool:
            for scene_id, timings in pool.imap_unordered(_job, pending):
                _accumulate(totals, timings, progress, scene_id)
    else:
        for job in pending:
            scene_id, timings = _job(job)
            _accumulate(totals, timings, progress, scene_id)
    on_disk = {split: all((out_dir / s / f"{scene_id}.npz").exists() for s, scene_id, _ in plan if s == split)
               for split in SPLITS}
    if not all(on_disk[split] for split in splits):
        return None  # other shards' scenes are still missing: their run (or a plain one) merges
    complete = [split for split in SPLITS if on_disk[split]]
    # Another --shard process's scenes, or splits not asked for: merged, not rebuilt, so they must be whole.
    others = [item for item in plan if item not in set(owned) and item[0] in complete]
    for split, scene_id, index in others:
        file = f"{split}/{scene_id}.npz"
        if problem := _shard_problem(out_dir / file, listed.get(file), scene_id, index, seed):
            raise ValueError(f"{out_dir / file}: damaged shard or not this dataset's ({problem}); run "
                             f"`vmnbench generate --out {out_dir} --splits {split}` without --shard to rebuild it")
    manifest = _manifest(out_dir, [item for item in plan if item[0] in complete], seed, resolved, cfg)
    if len(complete) < len(SPLITS):
        manifest["generated_splits"] = complete
    _atomic_write(out_dir / "manifest.json", json.dumps(manifest, indent=2, sort_keys=True) + "\n")
    manifest["timings"] = totals
    manifest["rebuilt"] = rebuilt
    return manifest


def _listed_shards(out_dir: Path, request: dict) -> dict[str, dict]:
    """The shards (file -> entry) of the manifest on disk, if it was written for this request."""
    try:
        manifest = read_manifest(out_dir)
    except ValueError:
        return {}   # none yet, or unreadable: it is written afresh
    if (manifest.get("seed"), manifest.get("config")) != (request["seed"], json.loads(json.dumps(request["config"]))):
        return {}   # copied from another dataset: its hashes say nothing about this one's shards
    listed = {}
    splits = manifest.get("splits") if isinstance(manifest.get("splits"), dict) else {}
    for entries in splits.values():
        for entry in entries if isinstance(entries, list) else []:
            if isinstance(entry, dict) and SHARD_KEYS <= entry.keys():
                listed[entry["file"]] = entry
    return listed


def _shard_problem(path: Path, entry: dict | None, scene_id: str, index: int, seed: int) -> str | None:
    """Why the shard at ``path`` is not the one this dataset holds there, or None when it is
    (held to its manifest entry if it has one, else to its zip's CRCs and its scene's identity)."""
    if entry is not None:
        return shard_difference(path, entry)
    try:
        with zipfile.ZipFile(path) as archive:
            failed = archive.testzip()
        if failed is not None:
            return f"member {failed} fails its CRC check"
        meta = shard_meta(path)
    except DAMAGED_ON_OPENING as err:
        return f"unreadable: {err}"
    expected = {"format_version": FORMAT_VERSION, "scene_id": scene_id, "scene_index": index, "seed": seed}
    found = {key: meta.get(key) for key in expected} if isinstance(meta, dict) else {}
    return None if found == expected else f"holds {found}, expected {expected}"


def _accumulate(totals: dict, timings: dict, progress, scene_id: str) -> None:
    for key, value in timings.items():
        totals[key] = totals.get(key, 0.0) + value
    if progress is not None:
        progress(scene_id, timings)


def _manifest(out_dir: Path, plan, seed: int, resolved: dict, cfg: DataConfig) -> dict:
    from importlib.metadata import PackageNotFoundError, version

    try:
        package_version = version("vmnbench")
    except PackageNotFoundError:
        package_version = "unknown"
    splits = {split: [] for split in SPLITS}
    counts = {split: {"scenes": 0, "frames": 0, "elements": {}} for split in SPLITS}
    for split, scene_id, index in plan:
        path = out_dir / split / f"{scene_id}.npz"
        meta = shard_meta(path)
        splits[split].append({"scene_id": scene_id, "file": f"{split}/{scene_id}.npz", "layout": meta["layout"],
                              "frames": len(meta["frame_ids"]), "bytes": path.stat().st_size,
                              "sha256": shard_sha256(path)})
        counts[split]["scenes"] += 1
        counts[split]["frames"] += len(meta["frame_ids"])
        for vector_map in meta["gt_maps"]:
            for element in vector_map["elements"]:
                label = element["label"]
                counts[split]["elements"][label] = counts[split]["elements"].get(label, 0) + 1
    return {"format_version": FORMAT_VERSION, "vmnbench_version": package_version, "seed": seed,
            "config": resolved, "window": {"x": list(cfg.window_x), "y": list(cfg.window_y)},
            "splits": splits, "counts": counts}


def _atomic_write(path: Path, text: str) -> None:
    with atomic_output(path) as handle:
        handle.write(text)
