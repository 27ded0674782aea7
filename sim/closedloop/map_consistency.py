"""The temporal consistency of the maps a planner saw over one closed-loop episode.

``MapClosedLoopEnv`` keeps the map it gave the planner, the ground-truth map and the ego pose at
every perception update; ``map_consistency`` scores them with ``vmn.consistency`` and the runner
summarizes its ``CONSISTENCY_KEYS`` over episodes.
"""
from __future__ import annotations

from vmn.types import VectorMap

#: The entries of ``map_consistency``, each None for an episode without a map.
CONSISTENCY_KEYS = ("persistence", "displacement", "mAP", "C-mAP", "gt_persistence", "gt_displacement")


def map_consistency(seen: list, classes) -> dict:
    """The temporal consistency (``vmn.consistency``) of the maps a planner saw at an episode's
    perception updates, ``seen`` = [(map, ground-truth map, world <- ego pose)], one scene:
    ``persistence``, ``displacement`` (m), ``mAP`` and ``C-mAP`` of the maps against the ground
    truth, the ground truth's own ``gt_persistence`` and ``gt_displacement`` (the floor of a map
    re-extracted every update), and ``num_pairs``."""
    from vmn.consistency import temporal_consistency

    if len(seen) < 2:
        return {**dict.fromkeys(CONSISTENCY_KEYS), "num_pairs": 0}
    maps, gts, poses = [], [], {}
    for index, (vector_map, truth, pose) in enumerate(seen):
        frame_id = f"episode/{index:06d}"   # one scene; the maps' own ids need not be unique
        maps.append(VectorMap(frame_id, vector_map.elements, vector_map.window))
        gts.append(VectorMap(frame_id, truth.elements, truth.window))
        poses[frame_id] = pose
    result = temporal_consistency(maps, poses, gts, classes=tuple(classes))
    floor = result["ground_truth"]
    return {"persistence": result["persistence"], "displacement": result["displacement"], "mAP": result["mAP"],
            "C-mAP": result["C-mAP"], "gt_persistence": floor["persistence"],
            "gt_displacement": floor["displacement"], "num_pairs": result["num_pairs"]}
