"""A picture of one frame: the six camera images with the ground truth projected onto them,
and a bird's-eye view of the LiDAR points (coloured by intensity) under the ground-truth map."""
from __future__ import annotations

import numpy as np

from vmn.types import Frame

CLASS_COLOURS = {"ped_crossing": "#1f77b4", "divider": "#ff7f0e", "boundary": "#d62728", "centerline": "#2ca02c"}
CAMERA_ORDER = ("CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT")


def project(points_ego: np.ndarray, intrinsics: np.ndarray, extrinsics: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates [N, 2] of ego-frame points [N, 3] and a mask of those in front of the camera."""
    camera = (points_ego - extrinsics[:3, 3]) @ extrinsics[:3, :3]
    in_front = camera[:, 2] > 0.5
    uv = camera @ intrinsics.T
    return uv[:, :2] / np.maximum(uv[:, 2:], 1e-6), in_front


def frame_figure(frame: Frame, path, centerlines: bool = False, dpi: int = 110) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from vmn.geometry import resample_polyline

    elements = [e for e in frame.gt_map.elements if centerlines or e.label != "centerline"]
    fig = plt.figure(figsize=(15, 7.5))
    grid = fig.add_gridspec(2, 4, width_ratios=[1, 1, 1, 1.3])
    by_name = {c.name: c for c in frame.cameras}
    for k, name in enumerate(CAMERA_ORDER):
        ax = fig.add_subplot(grid[k // 3, k % 3])
        ax.set_axis_off()
        ax.set_title(name, fontsize=8)
        camera = by_name.get(name)
        if camera is None:
            continue
        h, w = camera.image.shape[:2]
        ax.imshow(camera.image)
        for element in elements:
            dense = resample_polyline(element.points, 200)
            uv, ok = project(np.concatenate([dense, np.zeros((len(dense), 1))], axis=1),
                             camera.intrinsics, camera.extrinsics)
            uv[~ok] = np.nan
            ax.plot(uv[:, 0], uv[:, 1], color=CLASS_COLOURS[element.label], lw=0.8)
        ax.set_xlim(0, w)
        ax.set_ylim(h, 0)
    ax = fig.add_subplot(grid[:, 3])
    window = frame.gt_map.window
    lidar = frame.lidar
    inside = window.contains(lidar[:, :2].astype(np.float64)) if len(lidar) else np.zeros(0, bool)
    if inside.any():
        ax.scatter(-lidar[inside, 1], lidar[inside, 0], c=lidar[inside, 3], s=0.3, cmap="gray", vmin=0, vmax=1)
    for element in elements:
        ax.plot(-element.points[:, 1], element.points[:, 0], color=CLASS_COLOURS[element.label], lw=1.2,
                label=element.label)
    handles = {h.get_label(): h for h in ax.get_lines()}
    ax.legend(handles.values(), handles.keys(), fontsize=7, loc="upper right")
    ax.set_xlim(-window.ymax, -window.ymin)
    ax.set_ylim(window.xmin, window.xmax)
    ax.set_aspect("equal")
    ax.set_facecolor("#202020")
    ax.set_title(f"{frame.frame_id}: LiDAR (intensity) + ground truth, ego frame (x up)", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
