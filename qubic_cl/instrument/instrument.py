"""The QUBIC instrument of one physical band (spec 1-3.1).

:class:`QubicInstrument` bundles the horn array, the (possibly subset) focal plane and
the beam model, and evaluates everything that depends on a sub-frequency ν but not on
time: peak lists after the fraction cut, the detector-integration factor D_d, the
aperture, transmissions and the unit conversion. All quantities are float64 on the host.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import constants as C
from . import beams
from .bands import check_band
from .geometry import FocalPlane, HornArray, focal_plane, horn_array
from .optics import instrument_transmission

__all__ = ["QubicInstrument", "PeakSet", "unit_conversion", "check_nside"]


def check_nside(nside) -> int:
    """nside must be a power of 2 in [1, 8192] (int32 RING pixel indices in the kernels)."""
    ok = isinstance(nside, (int, np.integer)) and 1 <= nside <= 8192 and (nside & (nside - 1)) == 0
    if not ok:
        raise ValueError(f"nside: must be a power of 2 between 1 and 8192 (got {nside!r})")
    return int(nside)


def unit_conversion(nu, nside: int):
    """K_ν: µK_CMB per pixel → W m⁻² Hz⁻¹ per pixel (spec 3.1, absolute=False).

    K_ν = 1e-6 · 2 Ω_pix h ν³/c² · x eˣ/((eˣ−1)² T₀), x = hν/(k T₀)."""
    nu = np.asarray(nu, float)
    omega_pix = 4 * np.pi / (12 * nside ** 2)
    x = C.h * nu / (C.k_B * C.T_CMB)
    return (1e-6 * 2 * omega_pix * C.h * nu ** 3 / C.c ** 2 * x * np.exp(x)
            / (np.expm1(x) ** 2 * C.T_CMB))


@dataclass(frozen=True)
class PeakSet:
    """Synthesized-beam peaks of every detector at one sub-frequency, after the cut.

    Attributes
    ----------
    code : (npk,) int32, flat (k1, k2) index (k1 + kmax)(2 kmax + 1) + (k2 + kmax),
        for all detectors concatenated; detector d owns code[start[d]:start[d+1]],
        sorted by decreasing amplitude.
    start : (ndet + 1,) int64 offsets.
    theta, phi : (npk,) float64, peak direction in the instrument frame [rad].
    val : (npk,) float64, normalised amplitude B_prim(θ) Ω_peak/Ω_pix N_h.
    """

    code: np.ndarray
    start: np.ndarray
    theta: np.ndarray
    phi: np.ndarray
    val: np.ndarray

    def of(self, d: int) -> slice:
        return slice(int(self.start[d]), int(self.start[d + 1]))

    @property
    def counts(self) -> np.ndarray:
        return np.diff(self.start)


class QubicInstrument:
    """QUBIC FI instrument for one band.

    Parameters
    ----------
    band : 150 or 220 [GHz].
    kmax : int >= 0, largest interference order |k1|, |k2| (default 8).
    fraction : float in (0, 1], fraction of the summed peak amplitude kept per
        detector (default 0.99; spec 2.3).
    detectors : optional selection (index array, slice, boolean mask) of the packed
        992-detector focal plane; the operator works on any subset.
    """

    def __init__(self, band=150, kmax: int = 8, fraction: float = 0.99, detectors=None,
                 horns: HornArray | None = None, focal: FocalPlane | None = None):
        self.band = check_band(band)
        if not isinstance(kmax, (int, np.integer)) or not 0 <= kmax <= 64:
            raise ValueError(f"kmax: must be an integer in [0, 64] (got {kmax!r})")
        if not (isinstance(fraction, (int, float, np.floating)) and 0 < fraction <= 1):
            raise ValueError(f"fraction: must be in (0, 1] (got {fraction!r})")
        self.kmax = int(kmax)
        self.fraction = float(fraction)
        self.horns = horns if horns is not None else horn_array()
        fp = focal if focal is not None else focal_plane()
        self.detectors = fp if detectors is None else fp.subset(detectors)
        self.transmission = instrument_transmission(self.band)

    def __repr__(self):
        return (f"QubicInstrument(band={self.band}, ndet={self.ndet}, kmax={self.kmax}, "
                f"fraction={self.fraction})")

    @property
    def ndet(self) -> int:
        return self.detectors.ndet

    @classmethod
    def from_config(cls, cfg, band: int) -> QubicInstrument:
        """The instrument of ``band`` [GHz] described by a SimulationConfig (kmax,
        fraction and the first ``instrument.ndet`` packed detectors)."""
        i = cfg.instrument
        return cls(band, i.kmax, i.fraction, detectors=slice(0, i.ndet))

    def subset(self, selection) -> QubicInstrument:
        """The same instrument restricted to ``selection`` of its detectors."""
        return QubicInstrument(self.band, self.kmax, self.fraction, horns=self.horns,
                               focal=self.detectors.subset(selection))

    # --- per-detector geometry -------------------------------------------------------
    @property
    def boresight_offset(self) -> np.ndarray:
        """(ndet, 2) n_x, n_y of n = −p/|p|, the zeroth-order peak direction (spec 2.2)."""
        p = self.detectors.center
        n = -p / np.linalg.norm(p, axis=1, keepdims=True)
        return np.ascontiguousarray(n[:, :2])

    def k_grid(self):
        """(k1, k2) integer orders ravelled C-order from mgrid (k1 slow), and rotated kx, ky."""
        k1, k2 = np.mgrid[-self.kmax:self.kmax + 1, -self.kmax:self.kmax + 1]
        k1, k2 = k1.ravel(), k2.ravel()
        a = np.radians(self.horns.angle)
        return k1, k2, k1 * np.cos(a) - k2 * np.sin(a), k1 * np.sin(a) + k2 * np.cos(a)

    # --- ν-dependent, time-independent quantities --------------------------------------
    def peaks(self, nu: float, nside: int) -> PeakSet:
        """Peak list of every detector at ``nu`` [Hz] after the fraction cut (spec 2.2-2.3).

        Peaks of a detector are sorted by decreasing amplitude; ties are broken by the
        flat (k1, k2) index, lowest first (a stable sort), so the cut is deterministic.
        Detector d keeps its first imax_d peaks, imax_d = 1 + first index where the
        cumulative sum reaches fraction × total; peaks with zero amplitude (no physical
        direction, √(nx²+ny²) > 1) are never kept.
        """
        nside = check_nside(nside)
        lam = C.c / nu
        _, _, kx, ky = self.k_grid()
        n = self.boresight_offset
        nx = n[:, :1] - lam * kx / self.horns.spacing
        ny = n[:, 1:] - lam * ky / self.horns.spacing
        with np.errstate(invalid="ignore"):
            theta = np.arcsin(np.sqrt(nx ** 2 + ny ** 2))
        phi = np.arctan2(ny, nx)
        val = beams.primary_beam(theta, nu)
        val[~np.isfinite(val)] = 0.0
        order = np.argsort(-val, axis=1, kind="stable")
        sval = np.take_along_axis(val, order, axis=1)
        csum = np.cumsum(sval, axis=1)
        imax = np.argmax(csum >= self.fraction * csum[:, -1:], axis=1) + 1
        keep = (np.arange(val.shape[1])[None, :] < imax[:, None]) & (sval > 0)
        codes = np.broadcast_to(np.arange(val.shape[1]), val.shape)
        sel_code = np.take_along_axis(codes, order, axis=1)[keep]
        start = np.concatenate([[0], np.cumsum(keep.sum(axis=1))])
        norm = beams.peak_solid_angle(nu) / (4 * np.pi / (12 * nside ** 2)) * self.horns.nhorn
        return PeakSet(sel_code.astype(np.int32), start.astype(np.int64),
                       np.take_along_axis(theta, order, axis=1)[keep],
                       np.take_along_axis(phi, order, axis=1)[keep], sval[keep] * norm)

    def effective_horn_radius(self, nu: float) -> float:
        """r_eff [m]: single-mode correction r/√κ in the 150 band, κ = π r² Ω_prim ν²/c²;
        the physical radius in the 220 band (spec 1.3)."""
        r = self.horns.radius
        if self.band == 150:
            kappa = np.pi * r ** 2 * beams.primary_solid_angle(nu) * nu ** 2 / C.c ** 2
            return float(r / np.sqrt(kappa))
        return r

    def aperture(self, nu: float) -> float:
        """A_ap = N_open π r_eff² [m²] (0.0273913 at 150, 0.0547391 at 220)."""
        return self.horns.nhorn * np.pi * self.effective_horn_radius(nu) ** 2

    def detector_integration(self, nu: float) -> np.ndarray:
        """(ndet,) D_d = Ω_det,d/Ω_sec × B_sec(θ_d), Ω_det = S_det |cos θ_d|³/f² (spec 2.5)."""
        theta = self.detectors.theta
        z = self.detectors.center[:, 2]
        omega_det = -self.detectors.area / z ** 2 * np.cos(theta) ** 3
        return omega_det / beams.primary_solid_angle(nu) * beams.secondary_beam(theta, nu)

    def tod_factor(self, nu: float, dnu: float, nside: int) -> np.ndarray:
        """(ndet,) K_ν Δν A_ap T_inst D_d [W per µK_CMB per unit peak value] (spec 3.1)."""
        return (unit_conversion(nu, nside) * dnu * self.aperture(nu) * self.transmission
                * self.detector_integration(nu))
