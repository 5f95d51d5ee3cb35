"""Pointing: per-sample telescope orientation, HWP angle and the galactic→instrument
rotations (spec 3.4).

Conventions (the reference's): angles in degrees; horizontal frame 'NE' with x = North,
y = East, z = zenith (a left-handed, det = −1 frame), azimuth from North toward East;
R_t = [Rz(az) Ry(90° − el) Rz(pitch)]ᵀ · E2H(t) · G2E, with G2E the galactic→ICRS matrix
and E2H(t) the equatorial→horizontal reflection at the local sidereal time of
Duffett-Smith's approximation (no precession/nutation: ICRS is treated as the equator of
date, as the reference does).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from datetime import UTC, datetime

import numpy as np

__all__ = ["Pointing", "galactic_to_equatorial", "equatorial_to_horizontal",
           "local_sidereal_time", "julian_date", "SITE_LATITUDE", "SITE_LONGITUDE",
           "DEFAULT_DATE", "PATCH_CENTER"]

SITE_LATITUDE = -(24 + 11 / 60)    # deg (Alto Chorrillos, Argentina)
SITE_LONGITUDE = -(66 + 28 / 60)   # deg, east-positive
DEFAULT_DATE = "2016-01-01 00:00:00"
PATCH_CENTER = (0.0, -57.0)        # RA, DEC [deg]

_G2E_SEED = np.array([[-0.0548755604, 0.4941094279, -0.8676661490],
                      [-0.8734370902, -0.4448296300, -0.1980763734],
                      [-0.4838350155, 0.7469822445, 0.4559837762]])


def galactic_to_equatorial() -> np.ndarray:
    """(3, 3) galactic → ICRS rotation: Q of the QR decomposition of the reference matrix."""
    return np.linalg.qr(_G2E_SEED)[0]


def _rz(a):
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1),
                     np.stack([z, z, o], -1)], -2)


def _ry(a):
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([c, z, s], -1), np.stack([z, o, z], -1),
                     np.stack([-s, z, c], -1)], -2)


def julian_date(date_obs: str, time) -> np.ndarray:
    """Julian date (UTC) of ``date_obs`` ('YYYY-MM-DD HH:MM:SS', UTC) + ``time`` [s]."""
    try:
        t0 = datetime.fromisoformat(str(date_obs)).replace(tzinfo=UTC)
    except ValueError as exc:
        raise ValueError(f"date_obs: expected 'YYYY-MM-DD HH:MM:SS' (got {date_obs!r})") from exc
    return 2440587.5 + (t0.timestamp() + np.asarray(time, float)) / 86400.0


def local_sidereal_time(jd, longitude: float) -> np.ndarray:
    """Local mean sidereal time [hours], Duffett-Smith's GST formula (spec 3.4)."""
    jd = np.asarray(jd, float)
    jd0 = np.floor(jd - 0.5) + 0.5
    T = (jd0 - 2451545.0) / 36525.0
    T0 = (6.697374558 + 2400.051336 * T + 0.000025862 * T ** 2) % 24
    gst = (T0 + 24 * (jd - jd0) * 1.002737909) % 24
    return (gst + longitude / 15.0) % 24


def equatorial_to_horizontal(lst_hours, latitude: float) -> np.ndarray:
    """(nsamp, 3, 3) equatorial → horizontal 'NE' matrices (x North, y East, z zenith)."""
    L = np.radians(15.0 * np.asarray(lst_hours, float))
    p = np.radians(latitude)
    sp, cp = np.sin(p), np.cos(p)
    cL, sL, z = np.cos(L), np.sin(L), np.zeros_like(L)
    return np.stack([np.stack([-sp * cL, -sp * sL, cp + z], -1),
                     np.stack([-sL, cL, z], -1),
                     np.stack([cp * cL, cp * sL, sp + z], -1)], -2)


@dataclass
class Pointing:
    """Telescope pointing, one entry per time sample.

    Attributes
    ----------
    azimuth, elevation, pitch, angle_hwp : (nsamp,) float64 [deg].
    time : (nsamp,) float64 [s] since ``date_obs``.
    date_obs : str, UTC start 'YYYY-MM-DD HH:MM:SS'.
    latitude, longitude : site [deg] (east-positive longitude).
    period : sampling period τ_s [s].
    fix_az : if True the rotations are horizontal only (no sky rotation).
    rotations : optional (nsamp, 3, 3) galactic → instrument matrices given directly
        (then azimuth/elevation/pitch are informative only).
    """

    azimuth: np.ndarray
    elevation: np.ndarray
    pitch: np.ndarray
    angle_hwp: np.ndarray
    time: np.ndarray | None = None
    date_obs: str = DEFAULT_DATE
    latitude: float = SITE_LATITUDE
    longitude: float = SITE_LONGITUDE
    period: float = 1.0
    fix_az: bool = False
    rotations: np.ndarray | None = field(default=None, repr=False)

    def __post_init__(self):
        names = ("azimuth", "elevation", "pitch", "angle_hwp")
        arrs = [np.atleast_1d(np.asarray(getattr(self, n), float)) for n in names]
        n = arrs[0].size
        if n == 0:
            raise ValueError("pointing: no samples (azimuth is empty)")
        for name, a in zip(names, arrs):
            if a.ndim != 1 or a.size != n:
                raise ValueError(f"{name}: must be 1-d with {n} samples (got shape {a.shape})")
            if not np.all(np.isfinite(a)):
                raise ValueError(f"{name}: contains NaN or inf")
            setattr(self, name, a)
        if not self.period > 0:
            raise ValueError(f"period: must be > 0 s (got {self.period})")
        self.time = (np.arange(n) * self.period if self.time is None
                     else np.asarray(self.time, float))
        if self.time.shape != (n,):
            raise ValueError(f"time: must have {n} samples (got shape {self.time.shape})")
        julian_date(self.date_obs, 0.0)   # validates the date string
        if self.rotations is not None:
            r = np.asarray(self.rotations, float)
            if r.shape != (n, 3, 3):
                raise ValueError(f"rotations: must have shape ({n}, 3, 3) (got {r.shape})")
            if not np.allclose(r @ r.transpose(0, 2, 1), np.eye(3), atol=1e-6):
                raise ValueError("rotations: matrices must be orthogonal")
            self.rotations = r

    def __len__(self):
        return self.nsamp

    @property
    def nsamp(self) -> int:
        return self.azimuth.size

    @classmethod
    def from_rotations(cls, rotations, angle_hwp, period: float = 1.0):
        """Pointing given directly by (nsamp, 3, 3) galactic→instrument matrices and HWP
        angles [deg]."""
        r = np.asarray(rotations, float)
        if r.ndim != 3 or r.shape[1:] != (3, 3):
            raise ValueError(f"rotations: must have shape (nsamp, 3, 3) (got {r.shape})")
        z = np.zeros(len(r))
        return cls(z, z, z, angle_hwp, period=period, rotations=r)

    @classmethod
    def random(cls, npointings: int, seed: int = 1, center=PATCH_CENTER, dtheta: float = 15.0,
               hwp_stepsize: float = 15.0, date_obs: str = DEFAULT_DATE, period: float = 1.0,
               latitude: float = SITE_LATITUDE, longitude: float = SITE_LONGITUDE):
        """Random pointings uniform on the spherical cap of radius ``dtheta`` [deg] around
        ``center`` = (RA, DEC) [deg], with the reference's draw order (spec 3.4):
        RandomState(seed): θ, φ, pitch, then HWP steps in {0, step, ..., 90}."""
        if not isinstance(npointings, (int, np.integer)) or npointings < 1:
            raise ValueError(f"npointings: must be an integer >= 1 (got {npointings!r})")
        if not 0 < dtheta <= 180:
            raise ValueError(f"dtheta: must be in (0, 180] deg (got {dtheta})")
        if not 0 < hwp_stepsize <= 90:
            raise ValueError(f"hwp_stepsize: must be in (0, 90] deg (got {hwp_stepsize})")
        r = np.random.RandomState(seed)
        cd = np.cos(np.radians(dtheta))
        theta = np.degrees(np.arccos(cd + (1 - cd) * r.rand(npointings)))
        phi = r.rand(npointings) * 360
        pitch = r.rand(npointings) * 360
        hwp = r.randint(0, int(90 / hwp_stepsize + 1), npointings) * hwp_stepsize
        th, ph = np.radians(theta), np.radians(phi)
        v = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], -1)
        ra, dec = np.radians(center[0]), np.radians(center[1])
        v = v @ (_rz(np.array(ra)) @ _ry(np.array(np.pi / 2 - dec))).T
        time = np.arange(npointings) * period
        lst = local_sidereal_time(julian_date(date_obs, time), longitude)
        hor = np.einsum("nij,nj->ni", equatorial_to_horizontal(lst, latitude), v)
        el = np.degrees(np.arcsin(np.clip(hor[:, 2], -1, 1)))
        az = np.degrees(np.arctan2(hor[:, 1], hor[:, 0])) % 360
        return cls(az, el, pitch, hwp, time=time, date_obs=date_obs, latitude=latitude,
                   longitude=longitude, period=period)

    def horizontal_to_instrument(self) -> np.ndarray:
        """(nsamp, 3, 3) [Rz(az) Ry(90° − el) Rz(pitch)]ᵀ."""
        m = (_rz(np.radians(self.azimuth)) @ _ry(np.radians(90 - self.elevation))
             @ _rz(np.radians(self.pitch)))
        return m.transpose(0, 2, 1)

    def galactic_to_instrument(self) -> np.ndarray:
        """(nsamp, 3, 3) R_t, galactic → instrument (spec 3.4), float64."""
        if self.rotations is not None:
            return self.rotations
        h2i = self.horizontal_to_instrument()
        if self.fix_az:
            return h2i
        lst = local_sidereal_time(julian_date(self.date_obs, self.time), self.longitude)
        return h2i @ equatorial_to_horizontal(lst, self.latitude) @ galactic_to_equatorial()

    def boresight(self) -> np.ndarray:
        """(nsamp, 3) galactic unit vector of the boresight (+z of the instrument)."""
        return self.galactic_to_instrument()[:, 2, :]
