"""Dataset generation: scenes -> shards -> manifest (``vmnbench generate``).

One shard is one scene, written to a temporary file beside ``<split>/<scene id>.npz``
and renamed when complete, so a shard on disk is always whole. Each scene draws everything
from its own seed, ``SeedSequence([seed, scene index])``: the bytes of a shard
do not depend on which worker wrote it or on what was generated before it, so
``--workers 2`` equals ``--workers 1`` and a resumed run equals an uninterrupted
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
(``generate_scene`` computes in its caller's process, with that process's dispatch).

Python API for other packages' tests::

    from sim.dataset import generate_dataset, quick_config
    manifest = generate_dataset(quick_config(), tmp_path)   # a tiny dataset in seconds
"""
from __future__ import annotations

import hashlib
import io
import json
import time
import tomllib
import warnings
import zipfile
from dataclasses import asdict
from pathlib import Path
from typing import Sequence

import numpy as np

from sim import dispatch
from sim.camera import CameraView, perturb, rig
from sim.config import DataConfig, SensorConfig, data_config, sensor_config
from sim.gt_map import MapExtractor
from sim.lidar import BOX_INTENSITY, scan
from sim.raster import GroundRaster, SceneGeometry, to_local_boxes
from sim.roads import build_road
from sim.static_map import build_static_map
from sim.traffic import simulate
from vmn.datasets.synthetic import (DAMAGED_ON_OPENING, FORMAT_VERSION, INTENSITY_SCALE, LIDAR_SCALE, SHARD_KEYS,
                                    SPLITS, read_manifest, shard_difference, shard_meta, shard_sha256)
from vmn import parallel
from vmn.io import atomic_output
from vmn.shards import shard_items
from vmn.types import Window

REPO_ROOT = Path(__file__).resolve().parent.parent
STAGES = ("road", "simulation", "map", "lidar", "camera", "write")
VEHICLE_PALETTE = np.array([[200, 30, 30], [30, 60, 160], [220, 220, 220], [30, 30, 30], [140, 140, 150],
                            [200, 160, 30], [40, 120, 60], [120, 40, 120]], dtype=np.float64)
PEDESTRIAN_COLOUR = np.array([170, 80, 60.0])
CLUTTER_COLOUR = np.array([110, 105, 100.0])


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


def stratified_layouts(layouts: Sequence[str], weights: Sequence[float], count: int) -> list[str]:
    """``count`` layouts in proportion to ``weights``: scene j takes the layout whose share of the
    cumulative weights holds the quantile (j + 1/2) / count (systematic sampling)."""
    edges = np.cumsum(np.asarray(weights, dtype=np.float64))
    quantiles = (np.arange(count) + 0.5) / count * edges[-1]
    return [layouts[int(i)] for i in np.searchsorted(edges, quantiles, side="right")]


def assigned_layouts(cfg: DataConfig) -> dict[int, str]:
    """Scene index -> layout for the scenes of ``cfg.stratify_layouts``' splits (others draw theirs)."""
    assigned, start = {}, 0
    for split, count in zip(SPLITS, (cfg.train_scenes, cfg.val_scenes, cfg.test_scenes)):
        if split in cfg.stratify_layouts:
            for offset, layout in enumerate(stratified_layouts(cfg.layouts, cfg.layout_weights, count)):
                assigned[start + offset] = layout
        start += count
    return assigned


def generate_scene(index: int, seed: int, cfg: DataConfig, sensors: SensorConfig,
                   timings: dict | None = None) -> dict[str, np.ndarray]:
    """All arrays of one scene's shard. ``timings`` (if given) accumulates seconds per stage."""
    timings = timings if timings is not None else {}
    clock = _Clock(timings)
    streams = np.random.SeedSequence([seed, index]).spawn(3)
    world_rng, traffic_rng, sensor_rng = (np.random.default_rng(s) for s in streams)
    weights = np.asarray(cfg.layout_weights, dtype=np.float64)
    drawn = cfg.layouts[int(world_rng.choice(len(cfg.layouts), p=weights / weights.sum()))]
    # The draw is made either way, so a scene keeps its random stream whichever layout it takes.
    layout = assigned_layouts(cfg).get(index, drawn)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        road = build_road(layout, world_rng)
    static = build_static_map(road, world_rng, cfg.crossings_per_km, cfg.junction_crossing_prob,
                              cfg.clutter_per_100m)
    clock.lap("road")
    rec = simulate(road, static, traffic_rng, warmup_s=cfg.warmup_s, duration_s=cfg.duration_s, hz=cfg.track_hz,
                   substeps=cfg.sim_substeps, spacing=tuple(cfg.vehicle_spacing), truck_fraction=cfg.truck_fraction,
                   van_fraction=cfg.van_fraction, pedestrian_rate=cfg.pedestrians_per_crossing_min)
    clock.lap("simulation")

    hz = cfg.track_hz
    stride = max(int(round(hz / cfg.keyframe_hz)), 1)
    past, future = int(round(cfg.track_past_s * hz)), int(round(cfg.track_future_s * hz))
    steps = [k for k in range(past, len(rec.timestamps) - future, stride) if rec.valid[0, k]]
    window = Window(cfg.window_x[0], cfg.window_x[1], cfg.window_y[0], cfg.window_y[1])
    extractor = MapExtractor(static, window, cfg.simplify_tolerance)
    geometry = SceneGeometry(static)
    cameras = rig(sensors)
    scene_id = f"scene-{index:04d}"
    out: dict[str, np.ndarray] = {}
    poses, maps, frame_ids = [], [], []
    reported = [perturb(extrinsics, sensors, sensor_rng) for _, _, extrinsics in cameras]
    views = [CameraView(intrinsics, extrinsics, sensors, sensors.raster_extent)
             for _, intrinsics, extrinsics in cameras] if sensors.cameras else []
    colours = _agent_colours(rec)
    for k, step in enumerate(steps):
        pose = _pose(rec.x[0, step], rec.y[0, step], rec.heading[0, step])
        frame_id = f"{scene_id}/{k:06d}"
        maps.append(extractor.extract(pose, frame_id).to_dict())
        poses.append(pose)
        frame_ids.append(frame_id)
        clock.lap("map")
        if not (sensors.lidar or sensors.cameras):
            continue
        raster = GroundRaster(geometry, pose[:2, 3], sensors.raster_extent, sensors.raster_resolution)
        boxes, intensity, box_colours = _boxes(rec, step, static, pose, colours)
        clock.lap("lidar")
        if sensors.lidar:
            points = scan(raster, pose, boxes, intensity, sensors, sensor_rng)
            out[f"lidar_xyz_{k:03d}"] = np.round(points[:, :3] * LIDAR_SCALE).astype(np.int16)
            out[f"lidar_i_{k:03d}"] = np.round(points[:, 3] * INTENSITY_SCALE).astype(np.uint8)
            clock.lap("lidar")
        if sensors.cameras:
            out[f"images_{k:03d}"] = np.stack([view.render(raster, pose, boxes, box_colours, sensor_rng)
                                               for view in views])
            clock.lap("camera")

    meta = {
        "format_version": FORMAT_VERSION, "scene_id": scene_id, "scene_index": index, "seed": seed,
        "layout": layout, "camera_names": [name for name, _, _ in cameras],
        "keyframe_steps": steps, "frame_ids": frame_ids, "track_past_steps": past, "track_future_steps": future,
        "track_ids": rec.track_ids, "agent_types": rec.agent_types, "gt_maps": maps,
    }
    out["meta"] = np.frombuffer(json.dumps(meta, sort_keys=True).encode("utf-8"), dtype=np.uint8)
    out["timestamps"] = rec.timestamps[steps].astype(np.float64)
    out["ego_pose"] = np.array(poses).reshape(-1, 4, 4)
    out["intrinsics"] = np.array([intrinsics for _, intrinsics, _ in cameras])
    out["extrinsics"] = np.array(reported)
    out["tracks_t"] = rec.timestamps
    for name in ("x", "y", "heading", "speed", "valid", "length", "width", "height", "crashed"):
        out[f"tracks_{name}"] = getattr(rec, name)
    out.update(static.to_arrays())
    return out


class _Clock:
    def __init__(self, timings: dict):
        self.timings, self.last = timings, time.perf_counter()

    def lap(self, stage: str) -> None:
        now = time.perf_counter()
        self.timings[stage] = self.timings.get(stage, 0.0) + now - self.last
        self.last = now


def _pose(x: float, y: float, heading: float) -> np.ndarray:
    c, s = np.cos(heading), np.sin(heading)
    pose = np.eye(4)
    pose[:2, :2] = [[c, -s], [s, c]]
    pose[0, 3], pose[1, 3] = x, y
    return pose


def _agent_colours(rec) -> np.ndarray:
    colours = []
    for track, kind in zip(rec.track_ids, rec.agent_types):
        if kind == "pedestrian":
            colours.append(PEDESTRIAN_COLOUR)
        else:
            digest = int(hashlib.sha256(track.encode()).hexdigest()[:8], 16)
            colours.append(VEHICLE_PALETTE[digest % len(VEHICLE_PALETTE)])
    return np.array(colours).reshape(-1, 3)


def _boxes(rec, step, static, pose, colours):
    """Boxes of the other agents and the clutter at ``step``, in the ego frame, with intensities and colours."""
    others = np.flatnonzero(rec.valid[:, step])
    others = others[others != 0]  # the ego's own body is not sensed
    agents = np.stack([rec.x[others, step], rec.y[others, step], np.zeros(len(others)), rec.heading[others, step],
                       rec.length[others], rec.width[others], rec.height[others]], axis=1)
    clutter = static.clutter
    clutter_boxes = np.stack([clutter[:, 0], clutter[:, 1], np.zeros(len(clutter)), clutter[:, 2],
                              clutter[:, 3], clutter[:, 4], clutter[:, 5]], axis=1) if len(clutter) else np.zeros((0, 7))
    near = np.hypot(clutter_boxes[:, 0] - pose[0, 3], clutter_boxes[:, 1] - pose[1, 3]) < 80.0
    clutter_boxes = clutter_boxes[near]
    boxes = to_local_boxes(np.concatenate([agents, clutter_boxes]), pose)
    kinds = [rec.agent_types[a] for a in others]
    intensity = np.array([BOX_INTENSITY["pedestrian" if t == "pedestrian" else "vehicle"] for t in kinds]
                         + [BOX_INTENSITY["clutter"]] * len(clutter_boxes))
    box_colours = np.concatenate([colours[others], np.tile(CLUTTER_COLOUR, (len(clutter_boxes), 1))])
    return boxes, intensity, box_colours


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
