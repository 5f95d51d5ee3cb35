"""Horn array and focal-plane geometry of the QUBIC Full Instrument (spec section 1).

Everything is generated from the design parameters; the collaboration's calibration
files (``CalQubic_HornArray_FI.fits``, ``CalQubic_DetArray_v4_FI.fits``) are used only
by the test-suite to check the generated layout.

Frame: the instrument frame "GRF" of spec 1.2, right-handed, horns at z = 0, focal plane
at z = -f, boresight +z. Positions in metres.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["HornArray", "FocalPlane", "horn_array", "focal_plane"]

#: number of horns removed at each end of rows 1..22 of the 22x22 grid (spec 1.3)
_HORN_REMOVED_PER_SIDE = (7, 5, 3, 2, 2, 1, 1, 0, 0, 0, 0, 0, 0, 0, 0, 1, 1, 2, 2, 3, 5, 7)
#: detectors removed from the outer column, per row counted from the outer row of a
#: quadrant inward (spec 1.4)
_DET_CORNER_CUT = (9, 8, 6, 5, 5, 3, 2, 2, 1)


@dataclass(frozen=True)
class HornArray:
    """The back-to-back horn array.

    Attributes
    ----------
    position : (nhorn, 3) float64, m, GRF frame (z = 0).
    row, column : (nhorn,) int, 1-based grid indices (id order = row-major).
    spacing : float, m (horn pitch d_h). angle : float, deg (counter-clockwise rotation).
    radius : float, m (physical inner radius).
    """

    position: np.ndarray
    row: np.ndarray
    column: np.ndarray
    spacing: float
    angle: float
    radius: float

    @property
    def nhorn(self) -> int:
        return len(self.position)


def horn_array(spacing: float = 0.014, angle: float = 45.0, radius: float = 0.0066,
               n: int = 22) -> HornArray:
    """The FI horn array: n x n grid, circular mask, rotated by ``angle`` deg (spec 1.3)."""
    if n != len(_HORN_REMOVED_PER_SIDE):
        raise ValueError(f"n: only the 22x22 FI horn grid is tabulated (got {n})")
    r, c = np.mgrid[1:n + 1, 1:n + 1]
    cut = np.asarray(_HORN_REMOVED_PER_SIDE)[:, None]
    kept = (c > cut) & (c <= n - cut)
    x0 = (c - (n + 1) / 2) * spacing
    y0 = (r - (n + 1) / 2) * spacing
    ca, sa = np.cos(np.radians(angle)), np.sin(np.radians(angle))
    # rows run along -Y before the rotation (create_grid convention)
    X = ca * x0 + sa * y0
    Y = sa * x0 - ca * y0
    pos = np.stack([X[kept], Y[kept], np.zeros(kept.sum())], axis=-1)
    return HornArray(pos, r[kept], c[kept], float(spacing), float(angle), float(radius))


@dataclass(frozen=True)
class FocalPlane:
    """A focal plane of bolometers, in packed order (the order of the TOD rows).

    Attributes
    ----------
    center : (ndet, 3) float64, m, GRF (z = -focal_length).
    corner : (ndet, 4, 3) float64, m, counter-clockwise vertices.
    quadrant : (ndet,) int, 1..4.
    index : (ndet,) int, index in the full packed focal plane (identifies a detector
        in a subset).
    focal_length : float, m.
    area : float, m², the detector area S_det used for every detector: the shoelace area
        of the first packed detector of the full focal plane (spec 1.4), kept by subsets.
    """

    center: np.ndarray
    corner: np.ndarray
    quadrant: np.ndarray
    index: np.ndarray
    focal_length: float
    area: float

    @property
    def ndet(self) -> int:
        return len(self.center)

    @property
    def theta(self) -> np.ndarray:
        """Detector zenith angle θ_d = atan2(√(x²+y²), z), rad (≈ π since z < 0)."""
        x, y, z = self.center.T
        return np.arctan2(np.hypot(x, y), z)

    def subset(self, selection) -> FocalPlane:
        """The detectors selected by ``selection`` (index array, slice or boolean mask)."""
        sel = np.arange(self.ndet)[selection]
        if sel.size == 0:
            raise ValueError("detector selection is empty")
        return FocalPlane(self.center[sel], self.corner[sel], self.quadrant[sel],
                          self.index[sel], self.focal_length, self.area)


def focal_plane(focal_length: float = 0.3, pitch: float = 0.003, gap: float = 0.0018,
                size: float = 0.0027, nside_grid: int = 34) -> FocalPlane:
    """The 992-detector FI focal plane in packed order (spec 1.4).

    The 34x34 grid (3 mm pitch, 1.8 mm extra gap between quadrants) is built in the raw
    ONAFP array indices (i = row, j = column), the corner staircase is cut in each quadrant,
    positions are moved to GRF by (x, y) -> (y, -x), and detectors are packed by quadrant
    (1..4), each quadrant row-major in its own 17x17 block rotated by 90° from the previous
    one (this reproduces the calibration file's ``ordering`` array).
    """
    h = nside_grid // 2
    if nside_grid != 34:
        raise ValueError(f"nside_grid: only the 34x34 FI grid is tabulated (got {nside_grid})")
    k = np.arange(h)
    # grid coordinates ±(gap/2 + pitch/2 + pitch k) = ±(0.0024 + 0.003 k) m, increasing
    g = np.concatenate([-(gap / 2 + pitch / 2 + pitch * k[::-1]), gap / 2 + pitch / 2 + pitch * k])

    # Quadrant 1 = raw top-right block; its local index is row-major; the other quadrants
    # are the same block rotated by +90° each (counter-clockwise in raw indices).
    local = np.arange(h * h).reshape(h, h)
    cut = np.zeros((h, h), bool)
    for a, n in enumerate(_DET_CORNER_CUT):
        cut[a, h - n:] = True
    order = np.empty((nside_grid, nside_grid), int)
    removed = np.empty((nside_grid, nside_grid), bool)
    quad = np.empty((nside_grid, nside_grid), int)
    blocks = [(slice(0, h), slice(h, None)), (slice(0, h), slice(0, h)),
              (slice(h, None), slice(0, h)), (slice(h, None), slice(h, None))]
    for q, (bi, bj) in enumerate(blocks):
        order[bi, bj] = np.rot90(local, q) + q * h * h
        removed[bi, bj] = np.rot90(cut, q)
        quad[bi, bj] = q + 1

    i, j = np.mgrid[0:nside_grid, 0:nside_grid]
    x_raw, y_raw = g[j], -g[i]
    kept = ~removed
    packed = np.argsort(order[kept], kind="mergesort")
    xr, yr = x_raw[kept][packed], y_raw[kept][packed]
    # counter-clockwise vertices in the raw frame, starting at (+,+)
    dx = 0.5 * size * np.array([1, -1, -1, 1])
    dy = 0.5 * size * np.array([1, 1, -1, -1])
    cx, cy = xr[:, None] + dx, yr[:, None] + dy
    # ONAFP -> GRF: (x, y) -> (y, -x)
    ndet = len(xr)
    z = np.full(ndet, -focal_length)
    corner = np.stack([cy, -cx, np.broadcast_to(z[:, None], cy.shape)], axis=-1)
    center = corner.mean(axis=1)
    x, y = corner[0, :, 0], corner[0, :, 1]
    area = float(0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))   # shoelace
    return FocalPlane(center, corner, quad[kept][packed], np.arange(ndet), float(focal_length),
                      area)
