"""Photon-noise NEP of every detector (spec 5.3).

The optical load of a bolometer is the sum of the emission of the sky (CMB, atmosphere)
and of the 18 optical components of spec 1.5, each seen through the transmissions of
everything that lies after it and the detector efficiency. Each component k contributes
a power P_k and a photon NEP²_k (shot + bunching terms, with the factor-2 convention
NEP² = 2 hν P (1 + P/(hν g)) in W²/Hz); the photon NEP of detector d is
NEP_pho,d = √(Σ_k NEP²_k,d + NEP²_env).

Two models are available:

* ``'head'`` (default): the reference's current code. Components before the horns are
  monochromatic at the band centre ν₀ with the single-mode throughput of the effective
  horn area; the horns and everything after them are Planck integrals over the band
  [ν₀(1 − 1/8) − 1 mHz, ν₀(1 + 1/8) + 1 mHz].
* ``'paper'``: the same code as it was in the paper's era. In the 150 band the integrals run
  from ν = 0 to 168 GHz; in the 220 band every component uses the monochromatic formula
  with its area and solid angle (the horns with the physical horn area; the
  environment, combiner, cold stop, dichroic and last filters without the secondary
  beam, the dichroic without its emissivity and transmissions) and the environment term
  takes its non-bunched part from packed detector 12, as the reference does.

The atmosphere (T = 270 K, transmission 1) has the emissivity of the band being
simulated, 0.081 at 150 GHz and 0.138 at 220 GHz, the physically intended values. The
reference takes it from the scene's ``filter_nu`` instead, whatever the band: 0.138 in both
bands in the current code; in the paper's era 0.081 in both bands for N⁻¹ and −0.0411
(extrapolated to 150 Hz) for the noise TOD. These are reproducible through
``emissivity_atm``.

Everything is per detector: the result for a detector does not depend on which other
detectors the instrument holds.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.integrate import quad

from .. import constants as C
from . import beams
from .bands import RELATIVE_BANDWIDTH
from .geometry import focal_plane
from .optics import DETECTOR_EFFICIENCY, optics_table

__all__ = ["DETECTOR_NEP", "T_ATMOSPHERE", "MODELS", "PhotonNoise", "atmosphere_emissivity",
           "photon_nep", "photon_noise"]

#: detector (phonon + readout) NEP of the FI bolometers [W/√Hz] (spec 1.4)
DETECTOR_NEP = 4.7e-17
#: atmosphere temperature [K] (QubicScene)
T_ATMOSPHERE = 270.0
MODELS = ("head", "paper")

#: atmosphere emissivity at 150 and 220 GHz (spec 5.3)
_EMISSIVITY_ATM = {150e9: 0.081, 220e9: 0.138}
#: solid angles seen by a detector from the combiner (π(1 − cos² atan ½) = π/5), the
#: dichroic (same) and the cold stop [sr] (spec 5.3)
OMEGA_COMBINER = np.pi * (1 - np.cos(np.arctan(0.5)) ** 2)
OMEGA_DICHROIC = OMEGA_COMBINER
OMEGA_COLDSTOP = 0.09
#: upper integration frequency of the 150 band in the paper-era reference code [Hz]
_PAPER_NU_UP = 168e9
#: the two band edges are moved outwards by this much [Hz] (the reference's tolerance)
_EDGE_TOL = 1e-3
#: packed detector whose non-bunched environment NEP the paper-era reference code
#: broadcasts to every detector in the 220 band
_PAPER_ENV_DETECTOR = 12
#: Stefan–Boltzmann constant [W m⁻² K⁻⁴]
_SIGMA_SB = 2 * np.pi ** 5 * C.k_B ** 4 / (15 * C.c ** 2 * C.h ** 3)


def atmosphere_emissivity(nu) -> np.ndarray:
    """ε_atm(ν): linear inter/extrapolation between 0.081 (150 GHz) and 0.138 (220 GHz),
    ``nu`` in Hz (QubicScene, spec 5.3)."""
    (n1, e1), (n2, e2) = _EMISSIVITY_ATM.items()
    return e1 + (np.asarray(nu, float) - n1) * (e2 - e1) / (n2 - n1)


@dataclass(frozen=True)
class PhotonNoise:
    """Photon-noise budget of the detectors of one instrument (spec 5.3).

    Attributes
    ----------
    names : (ncomp,) component names: 'cmb', 'atm', the 18 optics rows of spec 1.5, and
        'env' (the 5 K environment seen through the cold stop).
    power : (ncomp, ndet) optical power P_k absorbed by each detector [W].
    nep2 : (ncomp, ndet) NEP²_k [W²/Hz] (factor-2 convention).
    """

    names: tuple
    power: np.ndarray
    nep2: np.ndarray

    @property
    def nep(self) -> np.ndarray:
        """(ndet,) photon NEP √(Σ_k NEP²_k) [W/√Hz]."""
        return np.sqrt(self.nep2.sum(axis=0))

    @property
    def total_power(self) -> np.ndarray:
        """(ndet,) Σ_k P_k over the sky and the optical components, without the
        environment (as the reference's P_phot_tot) [W]."""
        return self.power[:-1].sum(axis=0)

    def component(self, name: str) -> int:
        return self.names.index(name)


def _check_model(model):
    if model not in MODELS:
        raise ValueError(f"model: must be one of {MODELS} (got {model!r})")


def photon_nep(instrument, emissivity_atm=None, model: str = "head") -> np.ndarray:
    """(ndet,) photon NEP [W/√Hz] of the detectors of ``instrument`` (spec 5.3).

    ``emissivity_atm`` defaults to the band's own value (0.081 at 150 GHz, 0.138 at
    220 GHz), not to the reference's value set by the scene's ``filter_nu``."""
    return photon_noise(instrument, emissivity_atm, model).nep


def photon_noise(instrument, emissivity_atm=None, model: str = "head") -> PhotonNoise:
    """Per-component photon power and NEP² of every detector of ``instrument``.

    Parameters
    ----------
    instrument : QubicInstrument (band, detectors).
    emissivity_atm : atmosphere emissivity; default ``atmosphere_emissivity(band)``
        (0.081 / 0.138).
    model : 'head' (default) or 'paper' (see the module docstring).
    """
    _check_model(model)
    nu0 = instrument.band * 1e9
    eps_atm = float(atmosphere_emissivity(nu0) if emissivity_atm is None else emissivity_atm)
    if not np.isfinite(eps_atm):
        raise ValueError(f"emissivity_atm: must be finite (got {emissivity_atm!r})")
    return _Budget(instrument, eps_atm, model).compute()


def _integrals(T, nu_lo, nu_hi):
    """Planck integrals over x = hν/kT ∈ [hν_lo/kT, hν_hi/kT]:
    I₁ = ∫x⁴/(eˣ−1), I₂ = ∫x⁴/(eˣ−1)², K₁ = ∫x³/(eˣ−1)."""
    a, b = C.h * nu_lo / (C.k_B * T), C.h * nu_hi / (C.k_B * T)

    def f(p, n):
        # x^p e^{-nx}/(1 − e^{-x})^n, overflow-free; → 0 at x = 0 for p > n
        return lambda x: 0.0 if x == 0 else x ** p * np.exp(-n * x) / (-np.expm1(-x)) ** n

    opts = dict(epsabs=0.0, epsrel=1e-12, limit=200)
    return (quad(f(4, 1), a, b, **opts)[0], quad(f(4, 2), a, b, **opts)[0],
            quad(f(3, 1), a, b, **opts)[0])


class _Budget:
    """The per-component NEP computation of spec 5.3 for one instrument."""

    def __init__(self, instrument, eps_atm, model):
        tab = optics_table(instrument.band)
        self.model = model
        self.band = instrument.band
        self.nu0 = instrument.band * 1e9
        self.dnu = self.nu0 * RELATIVE_BANDWIDTH
        self.names = ("cmb", "atm") + tuple(str(n) for n in tab["name"]) + ("env",)
        self.T = np.r_[C.T_CMB, T_ATMOSPHERE, tab["temperature"]]
        self.trans = np.r_[1.0, 1.0, tab["transmission"]]
        self.emis = np.r_[1.0, eps_atm, tab["emissivity"]]
        self.npol = np.r_[1, 1, tab["npol"]].astype(float)
        # product of the transmissions of everything after component k (1 for the last)
        tr_after = np.r_[np.cumprod(self.trans[::-1])[::-1][1:], 1.0]
        self.eta = self.emis * tr_after * DETECTOR_EFFICIENCY
        self.ib2b = self.names.index("ba2ba")
        self.S_det = instrument.detectors.area
        self.S_horns = instrument.horns.nhorn * np.pi * instrument.horns.radius ** 2
        self.S_horns_eff = instrument.aperture(self.nu0)
        self.omega_det, self.bsec = self._geometry(instrument.detectors)
        ncomp = len(self.names)
        self.power = np.zeros((ncomp, len(self.omega_det)))
        self.nep2 = np.zeros_like(self.power)

    def _geometry(self, det):
        """Ω_det = S_det |cos θ|³/f² [sr] and B_sec(θ_d) at ν₀ of the detectors ``det``
        (spec 2.5)."""
        theta = det.theta
        omega = -self.S_det / det.focal_length ** 2 * np.cos(theta) ** 3
        return omega, beams.secondary_beam(theta, self.nu0)

    # --- the two kinds of terms ---------------------------------------------------------
    def _modes(self, k, etendue):
        """g = npol · etendue · (ν₀/c)² Δν: number of photon modes, ``etendue`` [m² sr]."""
        return self.npol[k] * etendue * (self.nu0 / C.c) ** 2 * self.dnu

    def _monochromatic(self, k, etendue, eta=None):
        """P = η hν₀/(e^{hν₀/kT}−1) g, NEP² = 2hν₀P(1 + P/(hν₀ g)) (:meth:`_modes`)."""
        eta = self.eta[k] if eta is None else eta
        g = self._modes(k, etendue)
        hnu = C.h * self.nu0
        P = eta * hnu / np.expm1(hnu / (C.k_B * self.T[k])) * g
        return P, 2 * hnu * P * (1 + P / (hnu * g))

    def _band_integral(self, k, etendue, eta=None):
        """P = npol η p₄ K₁ · etendue, NEP² = 2 npol η p₅ (I₁ + η I₂) · etendue,
        p_n = (kT)ⁿ/(c²h³), integrals over the band (model 'head') or [0, 168 GHz] (model
        'paper', 150 band)."""
        T, npol = self.T[k], self.npol[k]
        eta = self.eta[k] if eta is None else eta
        if self.model == "head":
            lo = self.nu0 * (1 - RELATIVE_BANDWIDTH / 2) - _EDGE_TOL
            hi = self.nu0 * (1 + RELATIVE_BANDWIDTH / 2) + _EDGE_TOL
        else:
            lo, hi = 0.0, _PAPER_NU_UP
        I1, I2, K1 = _integrals(T, lo, hi)
        p4 = (C.k_B * T) ** 4 / (C.c ** 2 * C.h ** 3)
        p5 = p4 * C.k_B * T
        return (npol * eta * p4 * K1 * etendue,
                2 * npol * eta * p5 * (I1 + eta * I2) * etendue)

    def _set(self, k, P_nep2):
        self.power[k], self.nep2[k] = P_nep2

    # --- the budget ---------------------------------------------------------------------
    def compute(self) -> PhotonNoise:
        sky_beam = self.omega_det * self.bsec
        # (a) sky and components before the horns: single-mode throughput S_horns_eff
        for k in range(self.ib2b):
            self._set(k, self._monochromatic(k, self.S_horns_eff * sky_beam))
        if self.model == "paper" and self.band == 220:
            self._paper_220(sky_beam)
        else:
            self._integrated(sky_beam)
        # last filter (5.6 cm LPE / BDF, 0.35 K) over the half space (π sr), whole spectrum:
        # σT⁴/2 per polarization, and the reference's I₁ ≈ 24.9, I₂ ≈ 1.1 from x = 0 to ∞
        k = len(self.names) - 2
        T, eta, npol = self.T[k], self.eta[k], self.npol[k]
        p5 = (C.k_B * T) ** 5 / (C.c ** 2 * C.h ** 3)
        self.power[k] = eta * npol * self.S_det * _SIGMA_SB * T ** 4 / 2
        self.nep2[k] = 2 * eta * npol * self.S_det * np.pi * p5 * (24.9 + 1.1 * eta)
        return PhotonNoise(self.names, self.power, self.nep2)

    def _after_horns_solid_angles(self):
        """Solid angle [sr] through which each component between the horns and the last
        filter is seen: combiner, cold stop, dichroic, then ndf and the two next filters
        (π in the 150 band, Ω_dichro in the 220 band)."""
        rest = np.pi if self.band == 150 else OMEGA_DICHROIC
        return dict(zip(range(self.ib2b + 1, len(self.names) - 2),
                        (OMEGA_COMBINER, OMEGA_COLDSTOP, OMEGA_DICHROIC, rest, rest, rest)))

    def _env_eff(self):
        """ε_env: transmissions of the last 4 filters × detector efficiency."""
        return np.prod(self.trans[-4:]) * DETECTOR_EFFICIENCY

    def _integrated(self, sky_beam):
        """Horns and later components as Planck integrals (model 'head'; model 'paper' in
        the 150 band)."""
        ib = self.ib2b
        # horns: physical horn area (all modes), seen through the combiner
        self._set(ib, self._band_integral(ib, self.S_horns * sky_beam))
        # environment at the horn temperature through the cold stop (same for all detectors)
        eff = self._env_eff()
        self._set(-1, self._band_integral(ib, OMEGA_COLDSTOP * self.S_det, eta=eff))
        for k, omega in self._after_horns_solid_angles().items():
            self._set(k, self._band_integral(k, self.S_det * omega * self.bsec))

    def _paper_220(self, sky_beam):
        """Model 'paper', 220 band: every later component monochromatic at ν₀."""
        ib = self.ib2b
        self._set(ib, self._monochromatic(ib, self.S_horns * sky_beam))
        # environment: bunching per detector, non-bunched part of packed detector 12
        eff = self._env_eff()
        _, bsec12 = self._geometry(focal_plane().subset([_PAPER_ENV_DETECTOR]))
        etendue = OMEGA_COLDSTOP * self.S_det * self.bsec
        P, _ = self._monochromatic(ib, etendue, eta=eff)
        P12, _ = self._monochromatic(ib, OMEGA_COLDSTOP * self.S_det * bsec12, eta=eff)
        hnu = C.h * self.nu0
        self._set(-1, (P, 2 * hnu * P12 * (1 + P / (hnu * self._modes(ib, etendue)))))
        for k, omega in self._after_horns_solid_angles().items():
            # the reference's dichroic term has neither emissivity nor transmissions
            eta = 1.0 if self.names[k] == "dichro" else self.eta[k]
            self._set(k, self._monochromatic(k, self.S_det * omega, eta=eta))
