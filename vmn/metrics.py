"""Map AP with Chamfer and Fréchet distances, by the HDMapNet -> VectorMapNet -> MapTR protocol.

Protocol (README.md, "Map AP protocol"):
- every polyline is resampled to 100 points evenly spaced along its length;
- the distances are Chamfer and Fréchet, a closed polyline's Fréchet taken from every start and in
  both directions (``vmn.polyline_distance``);
- a class with no ground truth in the split has no AP and is left out of mAP, but its
  predictions (all false positives) are reported under ``unscored_classes`` and
  ``warnings``, never dropped silently;
- per class and threshold, predictions are sorted by score; each prediction's
  nearest ground truth (same frame, same class) is fixed first; it is a true
  positive when that distance is within the threshold and that ground truth is
  not yet taken, otherwise a false positive; a prediction in a frame without
  ground truth of its class is a false positive;
- AP = area under the precision-recall curve with the precision envelope (all
  points); a class's AP is the mean over thresholds, mAP the mean over classes.

Speed and memory (``MapAP``; ``map_ap`` is it over lists). Frames come one at a time (from
``vmn.io.iter_map_arrays``, a file is never held whole) and wait in a block of about
``BLOCK_ELEMENTS`` predictions; the block is scored and dropped, and of each prediction only its
score, frame, nearest ground truth and distance stay (48 bytes with both metrics). Each frame's
polylines are resampled together, so their samples do not depend on the blocks. In a block, per
class, each prediction's nearest ground truth is found by ``vmn.nearest_gt``: ground truth whose
bounding box is within the cutoff, the largest threshold (an R-tree of their boxes in a frame with
many), then lower bounds of the distances, and exact distances only where they can still matter.
Every distance within the cutoff is exact, so the APs are those of computing every pair, bit for
bit; AP is a sort, O(P log P). So time grows as the number of predictions (for a bounded number
of ground truths within reach of each: not with the square of a frame's size), and memory as one
block plus 48 bytes a prediction.
"""
from __future__ import annotations

from typing import Iterable, Sequence

import numpy as np

from vmn.geometry import resample_polylines
from vmn.io import MapArrays
from vmn.nearest_gt import nearest_resampled
from vmn.polyline_distance import METRICS, NUM_SAMPLES, check_metric
from vmn.types import LABELS, MAP_CLASSES, VectorMap

DEFAULT_THRESHOLDS = (0.5, 1.0, 1.5)
BLOCK_ELEMENTS = 16384  # predictions scored together by MapAP: their resampled points take 26 MB
_BLOCK_FRAMES = 1024  # and at most this many frames, so that the progress bar moves
_LABEL_CODE = {label: code for code, label in enumerate(LABELS)}


def map_ap(preds: Sequence[VectorMap], gts: Sequence[VectorMap], metric: str = "chamfer",
           thresholds: Sequence[float] = DEFAULT_THRESHOLDS,
           classes: Sequence[str] = MAP_CLASSES, progress: bool | None = False) -> dict:
    """Average precision per class and threshold, and mAP.

    Args:
        preds, gts: one ``VectorMap`` per frame, paired by ``frame_id`` (both lists
            must hold the same frames).
        metric: ``chamfer`` or ``frechet``.
        thresholds: distance thresholds in metres.
        classes: the classes to evaluate (add ``centerline`` to score it).
        progress: a progress bar on stderr (None: only on a terminal).

    Returns:
        ``{"per_class": {cls: {"0.5": ap, ..., "AP": mean, "num_gt": n, "num_pred": m}},
        "mAP": mean over classes, "thresholds": [...], "unscored_classes": {...},
        "warnings": [...]}``. A class with no ground truth anywhere has AP ``None`` and is
        left out of mAP; if it has predictions, they are all false positives, which the AP
        cannot count, so ``unscored_classes[cls] = {"false_positives": m}`` and a line in
        ``warnings`` say so.

    ``MapAP`` computes the same from frames given one at a time, e.g. read from a file as it goes.
    """
    check_metric(metric)
    thresholds = _checked_thresholds(thresholds)
    _paired_frame_ids(preds, gts)
    with MapAP(gts, (metric,), thresholds, classes, progress=progress) as scorer:
        scorer.add_all(preds)
        return scorer.results()[metric]


class MapAP:
    """``map_ap`` over predicted frames given one at a time, for one or more metrics at once.

        with MapAP(gts, ("chamfer", "frechet")) as scorer:
            scorer.add_all(vmn.io.iter_map_arrays(path))     # or add(frame) for each
            results = scorer.results()                       # {metric: map_ap's dict}

    The ground truth (``VectorMap``s or ``MapArrays``) is held; a predicted frame (either kind)
    waits until its block holds ``block_elements`` predictions, which are then scored and
    dropped (the module docstring), so memory holds one block and 48 bytes per prediction,
    whatever the size of the file. A frame id that the ground truth lacks, a ground-truth frame
    never given, or a frame given twice is a ``ValueError``, the first two from ``results`` with
    the message of ``map_ap``. ``progress``: a ``tqdm`` bar of frames scored on stderr (None:
    only on a terminal).
    """

    def __init__(self, gts: Sequence[VectorMap | MapArrays], metrics: Sequence[str] = METRICS,
                 thresholds: Sequence[float] = DEFAULT_THRESHOLDS, classes: Sequence[str] = MAP_CLASSES,
                 progress: bool | None = False, block_elements: int = BLOCK_ELEMENTS):
        self.metrics = tuple(metrics)
        for metric in self.metrics:
            check_metric(metric)
        self.thresholds = _checked_thresholds(thresholds)
        self.cutoff = max(self.thresholds)
        self.classes = tuple(classes)
        self.block_elements = block_elements
        self._gts = [g if isinstance(g, MapArrays) else MapArrays.from_map(g) for g in gts]
        ids = [g.frame_id for g in self._gts]
        if len(set(ids)) != len(ids):
            raise ValueError("gts: duplicate frame ids")
        if not ids:
            raise ValueError("gts: no frames to evaluate")
        self._index = {frame_id: i for i, frame_id in enumerate(ids)}
        codes = [_label_codes(g.labels) for g in self._gts]
        # A ground truth's index in its class is its frame's offset plus its rank in the frame.
        self._gt_offset, self._num_gt = {}, {}
        for label in self.classes:
            counts = np.array([np.count_nonzero(c == _LABEL_CODE.get(label, -1)) for c in codes], dtype=np.int64)
            self._gt_offset[label] = np.cumsum(counts) - counts
            self._num_gt[label] = int(counts.sum())
        self._seen = np.zeros(len(ids), dtype=bool)
        self._extra: list[str] = []
        self._block: list[tuple[int, MapArrays]] = []
        self._block_size = 0
        # Per class: chunks of frame indices and scores, and per metric of nearest ground truth and distance.
        self._kept = {label: {"frame": [], "score": [], **{m: ([], []) for m in self.metrics}}
                      for label in self.classes}
        self._bar = None
        if progress is not False:
            from tqdm import tqdm

            self._bar = tqdm(total=len(ids), desc="score", unit="frame", disable=None if progress is None else False,
                             leave=False)

    def __enter__(self) -> "MapAP":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Close the progress bar (``results`` does too)."""
        if self._bar is not None:
            self._bar.close()
            self._bar = None

    def add(self, pred: VectorMap | MapArrays) -> None:
        arrays = pred if isinstance(pred, MapArrays) else MapArrays.from_map(pred)
        index = self._index.get(arrays.frame_id)
        if index is None:
            self._extra.append(arrays.frame_id)   # an error in results(); nothing more is scored
            self._block, self._block_size = [], 0
            return
        if self._seen[index]:
            raise ValueError(f"preds: duplicate frame id {arrays.frame_id!r}")
        self._seen[index] = True
        if self._extra:
            return
        self._block.append((index, arrays))
        self._block_size += len(arrays.labels)
        if self._block_size >= self.block_elements or len(self._block) >= _BLOCK_FRAMES:
            self._score_block()

    def add_all(self, preds: Iterable[VectorMap | MapArrays]) -> None:
        for pred in preds:
            self.add(pred)

    def results(self) -> dict[str, dict]:
        """``{metric: map_ap's result}`` over the frames given."""
        self._score_block()
        self.close()
        missing = [frame_id for frame_id, i in self._index.items() if not self._seen[i]]
        if missing or self._extra:
            raise ValueError(_mismatch_message(missing, self._extra))
        out = {}
        for metric in self.metrics:
            per_class = {}
            for label in self.classes:
                kept, num_gt = self._kept[label], self._num_gt[label]
                frames = np.concatenate(kept["frame"]) if kept["frame"] else np.zeros(0, dtype=np.int64)
                # Frames came in the predictions' order: put them in the ground truth's, as the
                # order of equal scores decides their ranks.
                order = np.argsort(frames, kind="stable")
                scores = _joined(kept["score"], np.float64)[order]
                nearest, distance = (_joined(part, dtype)[order] for part, dtype
                                     in zip(kept[metric], (np.int64, np.float64)))
                entry = {str(t): (average_precision(scores, nearest, distance, num_gt, t) if num_gt else None)
                         for t in self.thresholds}
                entry["AP"] = float(np.mean([entry[str(t)] for t in self.thresholds])) if num_gt else None
                entry["num_gt"] = num_gt
                entry["num_pred"] = len(scores)
                per_class[label] = entry
            scored = [v["AP"] for v in per_class.values() if v["AP"] is not None]
            unscored = {label: {"false_positives": v["num_pred"]} for label, v in per_class.items()
                        if v["num_gt"] == 0 and v["num_pred"] > 0}
            out[metric] = {"per_class": per_class, "mAP": float(np.mean(scored)) if scored else None,
                           "thresholds": list(self.thresholds), "unscored_classes": unscored,
                           "warnings": unscored_warnings(unscored)}
        return out

    def _score_block(self) -> None:
        block, self._block, self._block_size = self._block, [], 0
        if not block:
            return
        preds = [(index, arrays, _label_codes(arrays.labels), resample_polylines(arrays.lines(), NUM_SAMPLES))
                 for index, arrays in block]
        gts = [(index, _label_codes(self._gts[index].labels),
                resample_polylines(self._gts[index].lines(), NUM_SAMPLES)) for index, _, _, _ in preds]
        for label in self.classes:
            code = _LABEL_CODE.get(label, -1)   # a label no element can have: no ground truth, no prediction
            pred_masks = [codes == code for _, _, codes, _ in preds]
            num_pred = sum(int(m.sum()) for m in pred_masks)
            if num_pred == 0:
                continue
            pred_frames = np.concatenate([np.full(int(m.sum()), index, dtype=np.int64)
                                          for (index, _, _, _), m in zip(preds, pred_masks)])
            pred_points = np.concatenate([points[m] for (_, _, _, points), m in zip(preds, pred_masks)])
            scores = np.concatenate([arrays.scores[m] for (_, arrays, _, _), m in zip(preds, pred_masks)])
            gt_masks = [codes == code for _, codes, _ in gts]
            gt_frames = np.concatenate([np.full(int(m.sum()), index, dtype=np.int64)
                                        for (index, _, _), m in zip(gts, gt_masks)])
            gt_points = np.concatenate([points[m] for (_, _, points), m in zip(gts, gt_masks)])
            gt_ids = np.concatenate([self._gt_offset[label][index] + np.arange(int(m.sum()))
                                     for (index, _, _), m in zip(gts, gt_masks)]).astype(np.int64)
            kept = self._kept[label]
            kept["frame"].append(pred_frames)
            kept["score"].append(scores)
            found = nearest_resampled(pred_frames, pred_points, gt_frames, gt_points, self.metrics, self.cutoff)
            for metric, (nearest, distance) in found.items():
                kept[metric][0].append(np.where(nearest >= 0, gt_ids[np.maximum(nearest, 0)], -1)
                                       if len(gt_ids) else nearest)
                kept[metric][1].append(distance)
        _release_free_memory()
        if self._bar is not None:
            self._bar.update(len(block))


def _release_free_memory() -> None:
    """Give the C heap's free pages back to the system (glibc's ``malloc_trim``; elsewhere nothing).

    A block's distance tables are freed when it is done, but glibc, having raised its mmap threshold
    to their size, takes them from the heap, where the small arrays kept of each block pin them:
    without this, the resident memory of scoring grew by about 9 MB a block (600 bytes a prediction)
    though the live memory did not.
    """
    global _MALLOC_TRIM
    if _MALLOC_TRIM is None:
        try:
            import ctypes

            _MALLOC_TRIM = ctypes.CDLL("libc.so.6").malloc_trim
        except (OSError, AttributeError):
            _MALLOC_TRIM = False
    if _MALLOC_TRIM:
        _MALLOC_TRIM(0)


_MALLOC_TRIM = None


def unscored_warnings(unscored: dict) -> list[str]:
    """One line per class whose predictions no AP counts (``map_ap``'s ``unscored_classes``)."""
    return [f"{label}: {entry['false_positives']} false positives, not in mAP (no ground truth of this class "
            "in the split, so it has no AP)" for label, entry in unscored.items()]


def average_precision(scores: np.ndarray, nearest: np.ndarray, distance: np.ndarray, num_gt: int,
                      threshold: float) -> float:
    """AP for one class and threshold from each prediction's nearest ground truth.

    In order of score, a prediction within ``threshold`` of its nearest ground truth takes it if
    no prediction before it did: the true positives are the first such prediction of each ground truth.
    """
    if num_gt == 0:
        raise ValueError("num_gt: AP is undefined without ground truth")
    order = np.argsort(-np.asarray(scores), kind="stable")
    hits = np.flatnonzero(np.asarray(distance)[order] <= threshold)
    _, first = np.unique(np.asarray(nearest)[order][hits], return_index=True)
    true_positive = np.zeros(len(order), dtype=bool)
    true_positive[hits[first]] = True
    return precision_envelope_ap(true_positive, num_gt)


def precision_envelope_ap(true_positive: np.ndarray, num_gt: int) -> float:
    """Area under the precision-recall curve of ranked detections, precision envelope, all points."""
    tp = np.cumsum(true_positive)
    fp = np.cumsum(~np.asarray(true_positive, dtype=bool))
    recall = np.concatenate([[0.0], tp / num_gt, [1.0]])
    precision = np.concatenate([[0.0], tp / np.maximum(tp + fp, 1), [0.0]])
    precision = np.maximum.accumulate(precision[::-1])[::-1]
    steps = np.flatnonzero(recall[1:] != recall[:-1])
    return float(np.sum((recall[steps + 1] - recall[steps]) * precision[steps + 1]))


def _checked_thresholds(thresholds: Sequence[float]) -> tuple[float, ...]:
    thresholds = tuple(float(t) for t in thresholds)
    if not thresholds or any(not np.isfinite(t) or t <= 0 for t in thresholds):
        raise ValueError(f"thresholds: need positive finite distances, got {list(thresholds)}")
    return thresholds


def _paired_frame_ids(preds: Sequence[VectorMap], gts: Sequence[VectorMap]) -> list[str]:
    pred_ids = [m.frame_id for m in preds]
    gt_ids = [m.frame_id for m in gts]
    for name, ids in (("preds", pred_ids), ("gts", gt_ids)):
        if len(set(ids)) != len(ids):
            raise ValueError(f"{name}: duplicate frame ids")
    if not gt_ids:
        raise ValueError("gts: no frames to evaluate")
    pred_set, gt_set = set(pred_ids), set(gt_ids)
    missing, extra = [i for i in gt_ids if i not in pred_set], [i for i in pred_ids if i not in gt_set]
    if missing or extra:
        raise ValueError(_mismatch_message(missing, extra))
    return gt_ids


def _mismatch_message(missing: Sequence[str], extra: Sequence[str]) -> str:
    """Ground-truth frames without prediction and predicted frames without ground truth, in one line."""
    example = (f"no prediction for frame {min(missing)!r}" if missing
               else f"prediction for unknown frame {min(extra)!r}")
    return (f"frame ids do not match: {len(missing)} ground-truth frames without prediction, "
            f"{len(extra)} predicted frames without ground truth ({example})")


def _label_codes(labels: Sequence[str]) -> np.ndarray:
    return np.array([_LABEL_CODE[label] for label in labels], dtype=np.int8)


def _joined(chunks: list[np.ndarray], dtype) -> np.ndarray:
    return np.concatenate(chunks) if chunks else np.zeros(0, dtype=dtype)
