"""Vertex tokenization on the BEV grid (the polyline generator's vocabulary).

The window is cut into ``nx x ny`` cells (200 x 100 at 0.3 m by default). As in the
official code, x values become tokens 1..nx and y values tokens 1..ny, with 0 kept
for end-of-sequence (EOS); a polyline flattens to ``x1, y1, x2, y2, ..., EOS``.
Decoding returns cell centres, so every coordinate comes back within half a cell.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vmn.types import DEFAULT_WINDOW, Window

EOS = 0


@dataclass(frozen=True)
class Grid:
    window: Window = DEFAULT_WINDOW
    nx: int = 200
    ny: int = 100

    @property
    def cell(self) -> tuple[float, float]:
        width, height = self.window.size
        return (width / self.nx, height / self.ny)

    def quantize(self, points: np.ndarray) -> np.ndarray:
        """[N, 2] metres -> [N, 2] int64 tokens (x in 1..nx, y in 1..ny); outside points are clamped."""
        points = np.asarray(points, dtype=np.float64)
        if not np.all(np.isfinite(points)):
            raise ValueError("points: non-finite coordinate (NaN or inf)")
        cx, cy = self.cell
        ix = np.floor((points[:, 0] - self.window.xmin) / cx).astype(np.int64)
        iy = np.floor((points[:, 1] - self.window.ymin) / cy).astype(np.int64)
        return np.stack([np.clip(ix, 0, self.nx - 1) + 1, np.clip(iy, 0, self.ny - 1) + 1], axis=1)

    def dequantize(self, tokens: np.ndarray) -> np.ndarray:
        """[N, 2] tokens -> [N, 2] cell centres in metres."""
        tokens = np.asarray(tokens)
        if tokens.size and (tokens[:, 0].min() < 1 or tokens[:, 0].max() > self.nx
                            or tokens[:, 1].min() < 1 or tokens[:, 1].max() > self.ny):
            raise ValueError(f"tokens: x must be in 1..{self.nx} and y in 1..{self.ny}")
        cx, cy = self.cell
        return np.stack([self.window.xmin + (tokens[:, 0] - 0.5) * cx,
                         self.window.ymin + (tokens[:, 1] - 0.5) * cy], axis=1)

    def encode(self, points: np.ndarray) -> np.ndarray:
        """A polyline as the flat token sequence ``x1, y1, ..., xN, yN, EOS`` (int64)."""
        return np.concatenate([self.quantize(points).reshape(-1), [EOS]])

    def decode(self, sequence: np.ndarray) -> np.ndarray:
        """Inverse of ``encode``: reads pairs up to the first EOS in an x position."""
        sequence = np.asarray(sequence, dtype=np.int64)
        x_positions = np.arange(0, len(sequence), 2)
        eos = x_positions[sequence[x_positions] == EOS]
        end = int(eos[0]) if len(eos) else len(sequence) - len(sequence) % 2
        pairs = sequence[:end].reshape(-1, 2)
        return self.dequantize(pairs)
