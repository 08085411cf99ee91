"""Calibration: robot 2's base pose in robot 1's frame from points both robots touched.

Both bases stand level (SCARA axes vertical), so the transform is a rotation alpha about
Z and a translation (X', Y', Z'): p1 = R(alpha) p2 + t, the paper's (X', Y', Z', alpha).
The rotation and the planar translation are the least-squares fit (2-D Kabsch: centroids,
then the angle that best aligns the centred point sets); Z' is the mean height offset.
Each point's residual is reported. The fit is refused when a residual exceeds the
tolerance, when the points are (nearly) collinear, or when they lie too close together,
since then the angle is poorly determined. Pure numpy, mm and degrees.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from gateway.config.tomlreader import Reader, read
from protocol.errors import CellsyncError

Array = NDArray[np.float64]

DEFAULT_TOLERANCE_MM = 0.5  # a touched point is good to a few tenths of a mm
MIN_SPREAD_MM = 100.0  # points closer together than this leave the angle poorly defined
MIN_WIDTH_MM = 20.0  # the points' extent across their main direction: not collinear


class CalibrationRefused(CellsyncError):
    def __init__(self, reason: str, result: Calibration | None = None) -> None:
        self.result = result
        super().__init__(reason)


@dataclass(frozen=True)
class Calibration:
    x: float
    y: float
    z: float
    alpha: float
    residuals: tuple[float, ...]  # mm, per point, 3-D

    def as_json(self) -> dict[str, Any]:
        return {
            "base": {
                "x": round(self.x, 4),
                "y": round(self.y, 4),
                "z": round(self.z, 4),
                "alpha": round(self.alpha, 5),
            },
            "residuals_mm": [round(r, 4) for r in self.residuals],
            "rms_mm": round(float(np.sqrt(np.mean(np.square(self.residuals)))), 4),
        }


def fit(p1: Array, p2: Array, tolerance_mm: float = DEFAULT_TOLERANCE_MM) -> Calibration:
    """Robot 2's base in robot 1's frame from matching points (n, 3) in each robot's frame."""
    p1, p2 = np.asarray(p1, dtype=float), np.asarray(p2, dtype=float)
    if p1.shape != p2.shape or p1.ndim != 2 or p1.shape[1] != 3:
        raise CalibrationRefused(f"need matching (n, 3) point lists, got {p1.shape} and {p2.shape}")
    if p1.shape[0] < 3:
        raise CalibrationRefused(
            f"need at least 3 points touched by both robots, got {p1.shape[0]}"
        )
    if not (np.all(np.isfinite(p1)) and np.all(np.isfinite(p2))):
        raise CalibrationRefused("a point is not finite")
    c1, c2 = p1[:, :2].mean(axis=0), p2[:, :2].mean(axis=0)
    a, b = p1[:, :2] - c1, p2[:, :2] - c2
    spread = float(np.max(np.linalg.norm(b[:, None] - b[None, :], axis=2)))
    if spread < MIN_SPREAD_MM:
        raise CalibrationRefused(
            f"the points lie within {spread:.1f} mm of each other; "
            f"spread them over at least {MIN_SPREAD_MM:g} mm"
        )
    width = float(np.linalg.svd(b, compute_uv=False)[-1] / math.sqrt(len(b)) * 2)
    if width < MIN_WIDTH_MM:
        raise CalibrationRefused(
            f"the points are (nearly) collinear: {width:.1f} mm across; need {MIN_WIDTH_MM:g}"
        )
    alpha = math.atan2(
        float(np.sum(b[:, 0] * a[:, 1] - b[:, 1] * a[:, 0])),
        float(np.sum(b[:, 0] * a[:, 0] + b[:, 1] * a[:, 1])),
    )
    c, s = math.cos(alpha), math.sin(alpha)
    rmat = np.array([[c, -s], [s, c]])
    t = c1 - rmat @ c2
    dz = float(np.mean(p1[:, 2] - p2[:, 2]))
    mapped = np.column_stack([p2[:, :2] @ rmat.T + t, p2[:, 2] + dz])
    residuals = np.linalg.norm(mapped - p1, axis=1)
    result = Calibration(
        float(t[0]), float(t[1]), dz, math.degrees(alpha), tuple(float(r) for r in residuals)
    )
    worst = int(np.argmax(residuals))
    if residuals[worst] > tolerance_mm:
        raise CalibrationRefused(
            f"point {worst} is {residuals[worst]:.3f} mm off the fit "
            f"(tolerance {tolerance_mm:g} mm): re-touch it or check both robots' tools",
            result,
        )
    return result


def load_points(path: str | Path) -> tuple[Array, Array, float]:
    """A points file: [[point]] r1 = [x, y, z], r2 = [x, y, z]; optional tolerance_mm."""

    def points_of(r: Reader, doc: dict[str, Any]) -> tuple[Array, Array, float]:
        top = r.table(doc, "", {"point", "tolerance_mm"})
        tol = r.number(top, "tolerance_mm", "tolerance_mm", DEFAULT_TOLERANCE_MM, positive=True)
        rows1, rows2 = [], []
        points = r.get(top, "point", "point")
        for i, t in enumerate(points if isinstance(points, list) else []):
            t = r.table(t, f"point[{i}]", {"r1", "r2"})
            rows1.append(r.vector(t, "r1", f"point[{i}].r1", 3))
            rows2.append(r.vector(t, "r2", f"point[{i}].r2", 3))
        return np.array(rows1), np.array(rows2), tol

    return read(path, points_of)
