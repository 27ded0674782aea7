"""Figures of a benchmark run: BEV maps, forecasts over each map setting, quality curves."""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

COLOURS = {"ped_crossing": "tab:blue", "divider": "tab:orange", "boundary": "tab:red", "centerline": "tab:green"}


def _draw_map(ax, vector_map, alpha=1.0, linestyle="-"):
    for element in vector_map.elements:
        ax.plot(element.points[:, 0], element.points[:, 1], color=COLOURS[element.label], alpha=alpha,
                linestyle=linestyle, lw=1.5)
    window = vector_map.window
    ax.set_xlim(window.xmin, window.xmax)
    ax.set_ylim(window.ymin, window.ymax)
    ax.set_aspect("equal")


def bev_maps(frames, predictions, out_dir: Path) -> None:
    """Ground truth (left) and prediction (right) for a few test frames, LiDAR underneath."""
    by_id = {m.frame_id: m for m in predictions}
    if not frames:
        return
    fig, axes = plt.subplots(len(frames), 2, figsize=(12, 3.2 * len(frames)), squeeze=False)
    for row, frame in zip(axes, frames):
        for ax, (title, vector_map) in zip(row, (("ground truth", frame.gt_map),
                                                ("predicted", by_id.get(frame.frame_id)))):
            if len(frame.lidar):
                ax.scatter(frame.lidar[:, 0], frame.lidar[:, 1], s=0.2, c="0.8")
            if vector_map is not None:
                _draw_map(ax, vector_map)
            ax.set_title(f"{frame.frame_id}: {title}")
    fig.tight_layout()
    fig.savefig(out_dir / "bev-pred-vs-gt.png", dpi=80)
    plt.close(fig)


def forecasts_over_maps(samples_by_source, forecasters, frames, pred_path, data_config, out_dir: Path,
                        count: int = 3) -> None:
    """The same agents forecast with no map, the ground-truth map and the predicted map."""
    settings = [s for s in ("none", "gt", "pred") if s in samples_by_source]
    samples = {s: samples_by_source[s][:count] for s in settings}
    if not samples[settings[0]]:
        return
    fig, axes = plt.subplots(len(samples[settings[0]]), len(settings), figsize=(5 * len(settings),
                                                                               3.5 * len(samples[settings[0]])),
                             squeeze=False)
    for column, source in enumerate(settings):
        trajs, probs = forecasters[source].predict_samples(samples[source])
        for row, (sample, modes, p) in enumerate(zip(samples[source], trajs, probs)):
            ax = axes[row][column]
            if sample.map is not None:
                _draw_map(ax, sample.map, alpha=0.6)
            history = sample.history[sample.history_valid]
            ax.plot(history[:, 0], history[:, 1], "k.-", lw=1, ms=3, label="history")
            ax.plot(sample.future[:, 0], sample.future[:, 1], "g-", lw=2, label="future")
            for mode, weight in zip(modes, p):
                ax.plot(mode[:, 0], mode[:, 1], "m-", alpha=0.3 + 0.7 * float(weight), lw=1)
            ax.set_xlim(-20, 40)
            ax.set_ylim(-15, 15)
            ax.set_aspect("equal")
            ax.set_title(f"{source}: {sample.frame_id} {sample.track_id}")
    fig.tight_layout()
    fig.savefig(out_dir / "forecasts-over-maps.png", dpi=80)
    plt.close(fig)


def sensitivity_curves(sensitivity: dict, forecasting: dict, map_results: dict, out_dir: Path) -> None:
    """minFDE against Chamfer mAP for each perturbation family, with the no-map and predicted-map points."""
    fig, ax = plt.subplots(figsize=(7, 5))
    for family, points in sensitivity.get("curves", {}).items():
        if points:
            ax.plot([100 * p["mAP"] for p in points], [p["minFDE"] for p in points], "o-", label=family)
    ax.axhline(forecasting["none"]["minFDE"], color="k", linestyle="--", label="no map")
    ax.plot([100 * map_results["chamfer"]["mAP"]], [forecasting["pred"]["minFDE"]], "k*", ms=14,
            label="predicted map")
    ax.plot([100.0], [forecasting["gt"]["minFDE"]], "ks", ms=8, label="ground-truth map")
    ax.set_xlabel("map quality: Chamfer mAP (%) against the ground truth")
    ax.set_ylabel("minFDE (m), K = 6")
    rho = sensitivity.get("spearman_map_vs_minFDE")
    ax.set_title(f"downstream error against map quality (Spearman {rho:.2f})" if rho is not None
                 else "downstream error against map quality")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out_dir / "minFDE-vs-map-quality.png", dpi=90)
    plt.close(fig)
