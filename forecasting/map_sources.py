"""Where the forecaster's map comes from: one interface, seven sources.

A map source is a callable ``source(frame) -> VectorMap | None`` giving the ego's
map of that frame in its ego frame:

- ``none``: always None; the model then runs without its map aggregator.
- ``gt``: the frame's ground-truth map.
- ``pred``: a map read from a JSON Lines file (``vmnbench predict-map``), by frame id.
- ``pred-noscore``: the same map with every instance and vertex score set to 1, as the
  ground truth carries them: the ablation that says what the mapper's confidence buys.
- ``perturbed``: the ground truth degraded by a named perturbation (``perturb.py``),
  seeded per frame so the same frame always gets the same degraded map.
- ``pred+bev``: the ``pred`` map, and the forecaster also reads the mapper's BEV features
  (``bev_tokens.py``: what the mapper saw, not only what it drew);
- ``bev``: the mapper's BEV features alone, no vector map (the vector source is ``none``).

The BEV features do not come through ``source(frame)``: they join the samples afterwards
(``bev_tokens.with_bev``), from a folder of ``predict-map --bev-out``; ``reads_bev`` says which
sources need them and ``reads_vector_map`` which have a vector map at all.

Every source hands out only the classes of its class set (``classes``, the run's protocol,
``vmn/protocol.py``): a perturbation acts on the ground truth already cut to them.
``forecaster_source`` builds a source as one forecaster reads it: its class set, and the lane
centres it derives from the map's lines when its config asks for them (``vmn/lanes.py``).
``check_classes`` is the guard the forecaster applies to every map it is given.
"""
from __future__ import annotations

import zlib
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from forecasting.perturb import PERTURBATIONS, perturb
from vmn.geometry import cut_polyline
from vmn.io import read_maps
from vmn.lanes import with_lane_centres
from vmn.protocol import keep_classes
from vmn.types import LABELS, Frame, MapElement, VectorMap

MAP_SOURCES = ("none", "gt", "pred", "pred-noscore", "perturbed", "pred+bev", "bev")
PREDICTED_SOURCES = ("pred", "pred-noscore", "pred+bev")   # the sources that read a predicted-map file
BEV_SOURCES = ("pred+bev", "bev")                          # the sources that read the mapper's BEV features


def reads_vector_map(source: str) -> bool:
    """Whether a forecaster of map source ``source`` has a vector map (and its map aggregator)."""
    return source not in ("none", "bev")


def reads_bev(source: str) -> bool:
    """Whether a forecaster of map source ``source`` attends to the mapper's BEV features."""
    return source in BEV_SOURCES


@dataclass
class NoMap:
    name: str = "none"

    def __call__(self, frame: Frame) -> None:
        return None


@dataclass
class GroundTruthMap:
    classes: tuple[str, ...] = LABELS
    name: str = "gt"

    def __call__(self, frame: Frame) -> VectorMap:
        return keep_classes(frame.gt_map, self.classes)


class PredictedMap:
    """Maps from a JSON Lines file; a frame without a line is an error, not an empty map.

    With ``scores`` False every element keeps its place and class but reads as certain (instance
    score 1, no vertex scores), like a ground-truth element: the source ``pred-noscore``.
    """

    def __init__(self, path: str | Path, classes: tuple[str, ...] = LABELS, scores: bool = True,
                 name: str | None = None):
        self.path = Path(path)
        self.classes = classes
        self.scores = scores
        self.name = name or ("pred" if scores else "pred-noscore")
        self.maps = {m.frame_id: m for m in read_maps(self.path)}

    def __call__(self, frame: Frame) -> VectorMap:
        try:
            vector_map = keep_classes(self.maps[frame.frame_id], self.classes)
        except KeyError:
            raise ValueError(f"{self.path}: no predicted map for frame {frame.frame_id!r}") from None
        return vector_map if self.scores else without_scores(vector_map)


def without_scores(vector_map: VectorMap) -> VectorMap:
    """``vector_map`` with every element certain: instance score 1.0 and no vertex scores."""
    return replace(vector_map, elements=[replace(element, score=1.0, point_scores=None)
                                         for element in vector_map.elements])


@dataclass
class PerturbedMap:
    """The ground truth degraded by ``perturbation`` at ``strength`` (``forecasting/perturb.py``).

    Flickering (``coherent`` False, the default): seeded by (seed, crc32(frame id)), every frame
    draws its own error. Coherent: seeded by (seed, crc32(scene id)), the scene part of the frame
    id ``<scene>/<index>``, and tied to the world through the frame's ego pose
    (``perturb_coherent``), so every frame of a scene carries the same error: the same shift, the
    same displacement field, the same stretches of line dropped or flipped. ``world_tied`` without
    ``coherent``: the coherent variant's kind of error seeded by the frame, the flickering control
    with the same per-frame error as the coherent one (``perturb``'s dropout and class flips act on
    whole elements, the coherent ones on stretches of line). Either way a frame's map does not
    depend on the order frames are visited in.
    """

    perturbation: str
    strength: float
    seed: int = 0
    classes: tuple[str, ...] = LABELS
    name: str = "perturbed"
    coherent: bool = False
    world_tied: bool = False

    def __post_init__(self):
        from forecasting.perturb import COHERENT_PERTURBATIONS

        if self.perturbation not in PERTURBATIONS:
            raise ValueError(f"perturbation: unknown {self.perturbation!r}; "
                             f"expected one of {', '.join(PERTURBATIONS)}")
        if (self.coherent or self.world_tied) and self.perturbation not in COHERENT_PERTURBATIONS:
            raise ValueError(f"perturbation: {self.perturbation!r} has no coherent variant; expected one of "
                             f"{', '.join(COHERENT_PERTURBATIONS)}")

    def __call__(self, frame: Frame) -> VectorMap:
        gt = keep_classes(frame.gt_map, self.classes)
        if self.coherent:
            from vmn.consistency import split_frame_id

            seeded_by, _ = split_frame_id(frame.frame_id)   # the scene
        else:
            seeded_by = frame.frame_id   # so that a frame's map does not depend on visiting order
        rng = np.random.default_rng([self.seed, zlib.crc32(seeded_by.encode())])
        if self.coherent or self.world_tied:
            from forecasting.perturb import perturb_coherent

            degraded = perturb_coherent(gt, self.perturbation, self.strength, rng, frame.ego_pose)
        else:
            degraded = perturb(gt, self.perturbation, self.strength, rng)
        # Cut again after: a class flip or an invented element may take a class outside the set.
        return keep_classes(degraded, self.classes)


@dataclass
class ForecasterMap:
    """A map source as one forecaster reads it (``forecaster_view`` of each of its maps)."""

    source: object
    model_config: object   # the forecaster's ForecastModelConfig

    @property
    def name(self) -> str:
        return self.source.name

    def __call__(self, frame: Frame) -> VectorMap | None:
        return forecaster_view(self.source(frame), self.model_config)


def build_map_source(name: str, pred_maps: str | Path | None = None, perturbation: str | None = None,
                     strength: float = 0.0, seed: int = 0, classes: tuple[str, ...] = LABELS):
    if not reads_vector_map(name):
        return NoMap(name)
    if name == "gt":
        return GroundTruthMap(classes)
    if name in PREDICTED_SOURCES:
        if pred_maps is None:
            raise ValueError(f"map source {name!r} needs a predicted-map file (--pred-maps FILE.jsonl)")
        return PredictedMap(pred_maps, classes, scores=name != "pred-noscore", name=name)
    if name == "perturbed":
        if perturbation is None:
            raise ValueError(f"map source 'perturbed' needs a perturbation: one of {', '.join(PERTURBATIONS)}")
        return PerturbedMap(perturbation, strength, seed, classes)
    raise ValueError(f"map source: unknown {name!r}; expected one of {', '.join(MAP_SOURCES)}")


def forecaster_source(model_config, name: str, **options) -> ForecasterMap:
    """``build_map_source(name, **options)`` cut to ``model_config.map_classes`` (a
    ``ForecastModelConfig``), with its lane centres as that forecaster derives them."""
    return ForecasterMap(build_map_source(name, classes=model_config.map_classes, **options), model_config)


def forecaster_view(vector_map: VectorMap | None, model_config) -> VectorMap | None:
    """One map as a forecaster of ``model_config`` reads it: cut to its class set, with the lane
    centres derived from the map's own lines when its ``lane_centres`` asks for them and the map
    has no centerline of its own, and its long elements cut into pieces of at most
    ``element_length`` metres when that is set."""
    vector_map = keep_classes(vector_map, model_config.map_classes)
    if vector_map is None:
        return None
    if model_config.derives_lane_centres and not vector_map.of_class("centerline"):
        vector_map = with_lane_centres(vector_map, model_config.lane_config)
    if model_config.element_length > 0:
        vector_map = cut_elements(vector_map, model_config.element_length)
    return vector_map


def cut_elements(vector_map: VectorMap, max_length: float) -> VectorMap:
    """Each element of ``vector_map`` longer than ``max_length`` metres cut into equal pieces of
    at most that length (``vmn.geometry.cut_polyline``), in its place and in its order; a piece
    keeps its element's class and instance score and its share of the vertex scores."""
    elements = []
    for element in vector_map.elements:
        scores = element.point_scores
        columns = element.points if scores is None else np.column_stack([element.points, scores])
        pieces = cut_polyline(columns, max_length)
        if len(pieces) == 1:
            elements.append(element)
            continue
        elements += [MapElement(element.label, piece[:, :2], element.score, None if scores is None else piece[:, 2])
                     for piece in pieces]
    return VectorMap(vector_map.frame_id, elements, vector_map.window)


def check_classes(vector_map: VectorMap | None, model_config) -> None:
    """A ValueError when ``vector_map`` holds a class the forecaster was not trained on."""
    if vector_map is None:
        return
    allowed = set(model_config.map_classes) | ({"centerline"} if model_config.derives_lane_centres else set())
    extra = sorted({e.label for e in vector_map.elements} - allowed)
    if extra:
        raise ValueError(f"a map with class {extra[0]!r} reached a forecaster of the class set "
                         f"{', '.join(model_config.map_classes)}: maps must be cut to the forecaster's classes")
