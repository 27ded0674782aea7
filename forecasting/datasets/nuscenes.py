"""Forecasting splits of nuScenes through ``nuscenes-devkit`` (an optional extra, imported lazily).

Forecasting (``forecast_splits``, ``vmnbench train-forecast --kind nuscenes``) follows the
VectorMapNet paper's protocol (Table 4): samples cut from the annotated keyframes, 1 s of
history and 3 s of future. The keyframes are 2 Hz, so a step is one keyframe
(``forecast_data.dt = 0.5``): 3 history steps (the current one included) and 6 future
steps, all annotated. Nothing is interpolated: resampling the tracks to the suite's 10 Hz
would score forecasts against invented points and make minADE an average over 30 points of
which 24 are straight-line fills. Training cuts no extra samples between keyframes
(``train_offsets_steps = [0]``; the tracks hold no time between them). A nominal
step time is matched to the keyframe nearest it within 0.25 s (keyframes are 0.5 s apart
give or take a few tens of milliseconds), as ``forecasting.samples`` matches every track.
Only the tables (the metadata download) and the map expansion are read; no sensor file.
"""
from __future__ import annotations

from pathlib import Path

from vmn.datasets.nuscenes import open_nuscenes, scene_frames
from vmn.types import DEFAULT_WINDOW, LABELS, Frame, Window

KEYFRAME_DT = 0.5  # s between annotated keyframes (2 Hz)
#: The paper's protocol on nuScenes keyframes, as ``vmnbench`` options.
FORECAST_SETTINGS = ("--set forecast_data.dt=0.5 --set forecast_data.history_steps=3 "
                     "--set forecast_data.future_steps=6 --set forecast_data.train_offsets_steps=[0]")
#: Tables folder -> (the devkit's split that trains, the one that tests), in order of preference.
FORECAST_VERSIONS = {"v1.0-trainval": ("train", "val"), "v1.0-mini": ("mini_train", "mini_val")}
VAL_EVERY = 10  # every 10th scene of the official train split (by name) is the val split


def check_forecast_steps(dt: float, train_offsets_steps=(0,)) -> None:
    """A ValueError unless samples step from keyframe to keyframe (see the module docstring)."""
    if abs(dt - KEYFRAME_DT) > 1e-6:
        raise ValueError(f"forecast_data.dt = {dt:g}: nuScenes annotations are {1 / KEYFRAME_DT:g} Hz keyframes, "
                         f"so a forecasting step is {KEYFRAME_DT:g} s (the paper's 1 s of history and 3 s of future "
                         f"are 3 and 6 steps): {FORECAST_SETTINGS}")
    if tuple(train_offsets_steps) != (0,):
        raise ValueError(f"forecast_data.train_offsets_steps = {list(train_offsets_steps)}: nuScenes tracks have "
                         f"no time between keyframes, so an offset of k steps repeats an earlier keyframe's "
                         f"samples; use [0] ({FORECAST_SETTINGS})")



def forecast_splits(root: str | Path, dt: float = KEYFRAME_DT, train_offsets_steps=(0,),
                    val_every: int = VAL_EVERY, window: Window = DEFAULT_WINDOW, classes=LABELS,
                    version: str | None = None) -> dict[str, list[Frame]]:
    """Train / val / test keyframes (``scene_frames``, no sensors) of the nuScenes root ``root``.

    The split rule follows the devkit's official scene splits
    (``nuscenes.utils.splits.create_splits_scenes``): with ``v1.0-trainval`` tables, the
    ``val`` scenes are the test split (nuScenes' test split has no annotations; the paper
    scores on val) and the ``train`` scenes train; with ``v1.0-mini`` only, ``mini_val``
    tests and ``mini_train`` trains. ``v1.0-trainval`` is taken when a root holds both,
    unless ``version`` names one. Of the training scenes sorted by name, every
    ``val_every``-th one from the first (70 of the 700) is the val split, which picks the
    best epoch; whole scenes, so no val target is a training target. Scenes in no
    official list are left out. Maps hold every class (``classes``, centrelines
    included); the forecaster's map source cuts them to the class protocol.
    ``dt`` and ``train_offsets_steps`` are ``[forecast_data]``'s, checked by
    ``check_forecast_steps``.
    """
    check_forecast_steps(dt, train_offsets_steps)
    if val_every < 2:
        raise ValueError(f"val_every: expected at least 2 (one scene in val_every is val), got {val_every}")
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: no such folder")
    present = [v for v in FORECAST_VERSIONS if (root / v).is_dir()]
    if version is None:
        if not present:
            others = sorted(p.name for p in root.glob("v1.0-*") if p.is_dir())
            detail = (f"found {', '.join(others)}, which has no annotations" if others
                      else "is this a nuScenes root?")
            raise FileNotFoundError(f"{root}: forecasting needs annotated tables, a v1.0-trainval/ or v1.0-mini/ "
                                    f"folder ({detail})")
        version = present[0]
    elif version not in FORECAST_VERSIONS:
        raise ValueError(f"version: forecasting reads {' or '.join(FORECAST_VERSIONS)}, got {version!r}")
    nusc = open_nuscenes(root, version)
    from nuscenes.utils.splits import create_splits_scenes

    official = create_splits_scenes()
    train_split, test_split = FORECAST_VERSIONS[version]
    names = sorted(s["name"] for s in nusc.scene)
    training = [n for n in names if n in set(official[train_split])]
    testing = [n for n in names if n in set(official[test_split])]
    if len(training) < 2 or not testing:
        raise ValueError(f"{root / version}: forecasting needs two scenes of the devkit's {train_split!r} split "
                         f"(one in {val_every} is val) and one of its {test_split!r} split; found "
                         f"{len(training)} and {len(testing)} among the {len(names)} scenes")
    val = training[::val_every]
    scenes = {"train": [n for n in training if n not in set(val)], "val": val, "test": testing}
    geometries: dict = {}
    return {split: [frame for name in chosen for frame in scene_frames(nusc, name, window, classes, sensors=False,
                                                                       geometries=geometries)]
            for split, chosen in scenes.items()}
