"""Typed configuration of a qubic_cl run, loaded from / written to TOML.

Every section is a dataclass; ``SimulationConfig.load(path, overrides)`` reads a file in
which any key may be omitted (defaults below) and applies ``key=value`` overrides (the
CLI's ``--set``); ``validate()`` checks every value before any computation, raising
``ConfigError`` with the dotted name of the parameter and the accepted range.
``to_toml()`` writes the full configuration back (``qubic-cl init``).
Units: frequencies GHz in band names, angles deg, durations as stated per field.
"""
from __future__ import annotations

import dataclasses
import math
import tomllib
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import UserError
from .pointing import julian_date

__all__ = ["ConfigError", "InstrumentConfig", "BandConfig", "PointingConfig", "SkyConfig",
           "NoiseConfig", "MapMakingConfig", "AnalysisConfig", "ScanConfig", "CMMConfig",
           "SimulationConfig", "STRATEGIES", "ESTIMATORS", "DUST_MODELS", "CMM_COMPONENTS",
           "CMM_BETA_RANGE", "CMM_MIXINGS", "apply_overrides"]

STRATEGIES = ("random", "repeat", "sweeping", "file")
#: sky.dust_model (qubic_cl.sky.dust.DUST_MODELS)
DUST_MODELS = ("mbb", "varying-beta", "decorrelated")
#: cmm.components: the components component map-making models (qubic_cl.cmm.COMPONENTS),
#: in the order its files list them
CMM_COMPONENTS = ("cmb", "dust")
#: cmm.beta_start: the physical range of β_d of the CMM fit (qubic_cl.cmm.BETA_RANGE)
CMM_BETA_RANGE = (0.5, 3.0)
#: cmm.mixing: parametric = the MBB of β_d, T_d fixed | blind = W fitted entry by entry
CMM_MIXINGS = ("parametric", "blind")


class ConfigError(UserError, ValueError):
    """An invalid configuration value (the message names the parameter)."""


def _require(cond, name, msg, value):
    if not cond:
        raise ConfigError(f"{name}: {msg} (got {value!r})")


@dataclass(frozen=True)
class Range:
    """The accepted interval of one numeric key: ``[lo, hi]``, an end excluded where
    ``lo_open`` / ``hi_open``; ``unit`` and ``note`` complete the refusal's message."""

    lo: float
    hi: float
    lo_open: bool = False
    hi_open: bool = False
    unit: str = ""
    note: str = ""

    def __contains__(self, v) -> bool:
        above = v > self.lo if self.lo_open else v >= self.lo
        below = v < self.hi if self.hi_open else v <= self.hi
        return bool(above and below)

    def __str__(self) -> str:
        def number(x):
            return str(int(x)) if float(x).is_integer() else f"{x:g}"
        text = (f"{'(' if self.lo_open else '['}{number(self.lo)}, {number(self.hi)}"
                f"{')' if self.hi_open else ']'}")
        return text + (f" {self.unit}" if self.unit else "") + (
            f" ({self.note})" if self.note else "")


#: seeds feed numpy's SeedSequence / default_rng and healpy's legacy global generator
SEED_MAX = 2 ** 32 - 1
_SEED = Range(0, SEED_MAX)
_FRACTION_OPEN = Range(0, 1, lo_open=True, hi_open=True)

#: Both bounds of every numeric key ("section.key"; a list key: one Range per element, or
#: one for all). Every key named seed* is in [0, 2**32 - 1]. Cross-key conditions
#: (nrec divides nsub, lmax <= 3 nside - 1, ...) are the sections' ``validate``.
BOUNDS = {
    "nside": Range(1, 8192),
    "instrument.kmax": Range(0, 64),
    "instrument.fraction": Range(0, 1, lo_open=True),
    "instrument.ndet": Range(1, 992),
    "bands.bands": Range(150, 220, note="150 or 220 GHz"),
    "bands.nsub": Range(1, 64),
    "bands.nrec": Range(1, 5),
    "pointing.npointings": Range(1, 10 ** 8),
    "pointing.center": (Range(-360, 360, unit="deg", note="RA"),
                        Range(-90, 90, unit="deg", note="DEC")),
    "pointing.dtheta": Range(0, 180, lo_open=True, unit="deg"),
    "pointing.hwp_stepsize": Range(0, 90, lo_open=True, unit="deg"),
    "pointing.nhwp_angles": Range(1, 360),
    "pointing.period": Range(0, 3600, lo_open=True, unit="s"),
    "pointing.duration": Range(0, 8784, lo_open=True, unit="h", note="at most a year"),
    "pointing.angspeed": Range(0, 30, lo_open=True, unit="deg/s"),
    "pointing.delta_az": Range(0, 360, lo_open=True, unit="deg"),
    "pointing.nsweeps_per_elevation": Range(1, 10 ** 6),
    "pointing.angspeed_psi": Range(0, 30, lo_open=True, unit="deg/s"),
    "pointing.maxpsi": Range(0, 90, unit="deg"),
    "sky.r": Range(0, 1),
    "sky.A_lens": Range(0, 10),
    "sky.A_d": Range(0, 1e6, unit="uK_CMB^2"),
    "sky.alpha_d": Range(-5, 5),
    "sky.beta_d": Range(-1, 5),
    "sky.T_d": Range(0, 1000, lo_open=True, unit="K"),
    "sky.beta_d_std": Range(0, 1),
    "sky.beta_d_gamma": Range(-4, 0),
    "sky.beta_d_fwhm": Range(0, 90, unit="deg", note="0: no smoothing"),
    "sky.dust_decorrelation": Range(0, 1),
    "sky.A_s": Range(0, 1e6, unit="uK_CMB^2"),
    "sky.alpha_s": Range(-5, 5),
    "sky.beta_s": Range(-6, 0),
    "noise.detector_nep": Range(0, 1e-12, unit="W/sqrt(Hz)"),
    "noise.fknee": Range(0, 1000, unit="Hz", note="0: white noise only"),
    "noise.fslope": Range(0, 10, lo_open=True),
    "noise.effective_duration": Range(0, 100, unit="yr", note="0: no rescaling"),
    "mapmaking.nsub_out": Range(0, 64, note="0: bands.nsub"),
    "mapmaking.coverage_cut": _FRACTION_OPEN,
    "mapmaking.tol": Range(0, 1, lo_open=True, hi_open=True,
                           note="a relative residual >= 1 stops the PCG before it starts"),
    "mapmaking.mc_tol": _FRACTION_OPEN,
    "mapmaking.maxiter": Range(1, 10 ** 6),
    "mapmaking.checkpoint_every": Range(1, 10 ** 6),
    "mapmaking.batch": Range(0, 64, note="0: chosen from the memory"),
    "mapmaking.deflation": Range(0, 256, note="0: no deflation"),
    "mapmaking.group_size": Range(0, 2 ** 20, note="0: all the MPI ranks in one group"),
    "analysis.nreal": Range(2, 10 ** 6),
    "analysis.aposize": Range(0, 90, unit="deg", note="0: the binary mask"),
    "analysis.mask_cut": Range(0, 1, hi_open=True, note="0: the map-making patch"),
    "analysis.nlb": Range(1, 10 ** 5),
    "analysis.lmin": Range(0, 10 ** 5),
    "analysis.lmax": Range(0, 3 * 8192 - 1, note="0: 2 nside"),
    "analysis.planck_channels": Range(30, 353, note="a Planck channel, GHz"),
    "analysis.nrec_spectral_imaging": Range(2, 5),
    "analysis.fsky": Range(0, 1, note="0: measured on the apodised mask"),
    "analysis.nwalkers": Range(6, 10 ** 5,
                               note="emcee needs 2 x the up to 3 free parameters"),
    "analysis.nsteps": Range(2, 10 ** 8),
    "analysis.discard": Range(0, 10 ** 8),
    "analysis.thin": Range(1, 10 ** 8),
    "scan.beta_d_std": Range(0, 1, lo_open=True),
    "scan.decorrelation_ratio": Range(0, 1, lo_open=True, hi_open=True,
                                      note="1: no decorrelation, the mbb sky"),
    "cmm.beta_start": Range(*CMM_BETA_RANGE, note="the physical range of the fit"),
    "cmm.nside_beta": Range(0, 8192, note="0: one β_d over the patch"),
    "cmm.beta_tol": Range(0, 0.5, lo_open=True, hi_open=True),
    "cmm.beta_step": Range(0, 1, lo_open=True),
    "cmm.max_outer": Range(3, 500),
    "cmm.tol": Range(0, 1, lo_open=True, hi_open=True,
                     note="a relative residual >= 1 stops the PCG before it starts"),
    "cmm.maxiter": Range(1, 10 ** 6),
}


@dataclass
class InstrumentConfig:
    """Instrument: synthesized-beam truncation and detector selection."""

    kmax: int = 8                 # largest interference order
    fraction: float = 0.99        # fraction of the peak amplitude kept per detector
    ndet: int = 992               # detectors per focal plane: the first ndet packed ones

    def validate(self, p="instrument"):
        """Every key here is a range of ``BOUNDS`` (``SimulationConfig.validate``)."""


@dataclass
class BandConfig:
    """Physical bands and their integration sub-frequencies (spec 4.1-4.2)."""

    bands: list = field(default_factory=lambda: [150, 220])   # GHz; [150, 220] = dual band
    nsub: int = 8                 # integration sub-frequencies per band
    nrec: int = 1                 # reconstructed sub-bands per band (divides nsub)
    rule: str = "trapezoid"       # 'trapezoid' (paper) or 'midpoint' (current reference code)

    def validate(self, p="bands"):
        _require(isinstance(self.bands, list) and 1 <= len(self.bands) <= 2
                 and all(b in (150, 220) for b in self.bands)
                 and len(set(self.bands)) == len(self.bands), f"{p}.bands",
                 "must be a list of distinct bands among [150, 220]", self.bands)
        _require(self.nsub % self.nrec == 0, f"{p}.nsub",
                 f"must be a multiple of {p}.nrec = {self.nrec}", self.nsub)
        _require(self.rule in ("trapezoid", "midpoint"), f"{p}.rule",
                 "must be 'trapezoid' or 'midpoint'", self.rule)
        _require(self.rule == "midpoint" or self.nsub >= 2, f"{p}.nsub",
                 "must be >= 2 with the trapezoid rule", self.nsub)


@dataclass
class PointingConfig:
    """Scanning strategy (spec 3.4)."""

    strategy: str = "random"      # random | repeat | sweeping | file (HDF5 pointing file)
    npointings: int = 1000        # random: samples; repeat: directions x HWP angles
    seed: int = 1                 # seed of the random directions and HWP angles
    center: list = field(default_factory=lambda: [0.0, -57.0])   # RA, DEC [deg]
    dtheta: float = 15.0          # cap radius [deg] (random / repeat)
    hwp_stepsize: float = 15.0    # step of the HWP angles [deg]
    nhwp_angles: int = 3          # repeat: HWP angles per direction (k 90/n deg)
    period: float = 1.0           # sampling period [s]
    date_obs: str = "2016-01-01 00:00:00"  # UTC start of the observation
    duration: float = 20.0        # sweeping: length of the scan [h]
    angspeed: float = 0.4         # sweeping azimuth speed [deg/s]
    delta_az: float = 20.0        # sweeping azimuth range [deg]
    nsweeps_per_elevation: int = 1  # sweeping: azimuth sweeps before the elevation changes
    angspeed_psi: float = 0.1     # sweeping pitch speed [deg/s]
    maxpsi: float = 10.0          # sweeping pitch amplitude [deg]
    random_hwp: bool = True       # sweeping: a random HWP angle per sample (false: one
                                  # step per sweep)
    file: str = ""                # strategy 'file': HDF5 pointing file

    def validate(self, p="pointing"):
        _require(self.strategy in STRATEGIES, f"{p}.strategy", f"must be one of {STRATEGIES}",
                 self.strategy)
        try:
            julian_date(self.date_obs, 0.0)
        except ValueError:
            raise ConfigError(f"{p}.date_obs: expected 'YYYY-MM-DD HH:MM:SS' UTC "
                              f"(got {self.date_obs!r})") from None
        if self.strategy == "file":
            _require(bool(self.file) and Path(self.file).is_file(), f"{p}.file",
                     "file not found", self.file)


@dataclass
class SkyConfig:
    """Sky model: CMB (r, A_lens) + thermal dust (MBB) + optional synchrotron."""

    cmb: bool = True              # include the CMB (camb, Planck 2018, tau = 0.054)
    r: float = 0.0                # tensor-to-scalar ratio
    A_lens: float = 1.0           # amplitude of the lensing B modes (1: all of them)
    seed_cmb: int = 1             # seed of the CMB realisation
    dust: bool = True             # include thermal dust (modified black body)
    A_d: float = 4.4              # BB dust amplitude D_ell(80) at 353 GHz [uK_CMB^2]
    alpha_d: float = -0.6         # slope of the dust BB spectrum: D_ell ∝ (ell/80)^alpha_d
    beta_d: float = 1.54          # dust spectral index (modified black body)
    T_d: float = 20.0             # dust temperature [K]
    dust_model: str = "mbb"       # mbb: one MBB, constant beta_d, T_d | varying-beta: beta_d
                                  # a Gaussian random field | decorrelated: MBB + moment
                                  # term, maps not proportional between frequencies
                                  # (qubic_cl.sky.dust); DUST_MODELS
    beta_d_std: float = 0.0       # varying-beta: pixel rms of the beta_d field, in (0, 1]
    beta_d_gamma: float = -2.5    # varying-beta: C_ell of the beta_d field ∝ ell^gamma,
                                  # in [-4, 0] (-2.5: coherent over tens of degrees)
    beta_d_fwhm: float = 0.0      # varying-beta: smoothing of the beta_d field [deg], in
                                  # [0, 90] (0: none; beta_d coherent over >~ fwhm)
    seed_beta: int = 5            # seed of the beta_d field
    dust_decorrelation: float = 0.0   # decorrelated: moment amplitude a in [0, 1]; the
                                  # 217x353 correlation ratio is 1/sqrt(1 + a² ln²(217/353))
    seed_dust_decorrelation: int = 8  # seed of the moment template of decorrelated
    dust_template: str = ""       # optional FITS (I, Q, U at 353 GHz, uK_CMB) instead of the
                                  # Gaussian field
    seed_dust: int = 2            # seed of the Gaussian dust field
    synchrotron: bool = False     # include synchrotron (power law in K_RJ)
    A_s: float = 2.0              # BB synchrotron D_ell(80) at 23 GHz [uK_CMB^2]
    alpha_s: float = -0.8         # slope of the synchrotron BB spectrum in ell
    beta_s: float = -3.0          # synchrotron spectral index
    seed_sync: int = 3            # seed of the Gaussian synchrotron field
    smoothing: bool = False       # smooth each sub-frequency map at the peak FWHM

    def validate(self, p="sky"):
        _require(self.dust_model in DUST_MODELS, f"{p}.dust_model",
                 f"must be one of {DUST_MODELS}", self.dust_model)
        if self.dust_model == "varying-beta":
            _require(self.beta_d_std > 0, f"{p}.beta_d_std",
                     "must be in (0, 1] with sky.dust_model = 'varying-beta'", self.beta_d_std)
        else:
            _require(self.beta_d_std == 0, f"{p}.beta_d_std",
                     f"must be 0 with sky.dust_model = {self.dust_model!r} (a beta_d varying "
                     "on the sky is sky.dust_model = 'varying-beta')", self.beta_d_std)
        _require(self.dust_model == "decorrelated" or self.dust_decorrelation == 0,
                 f"{p}.dust_decorrelation", f"must be 0 with sky.dust_model = "
                 f"{self.dust_model!r} (it is the amplitude of 'decorrelated')",
                 self.dust_decorrelation)
        if self.dust and self.dust_template:
            _require(Path(self.dust_template).is_file(), f"{p}.dust_template", "file not found",
                     self.dust_template)


@dataclass
class NoiseConfig:
    """Noise: detector + photon NEP, white (and optional 1/f), spec 5."""

    enabled: bool = True          # add noise to the TOD (false: noiseless TOD, the white
                                  # level still sets N⁻¹)
    detector: bool = True         # include the detector NEP
    photon: bool = True           # include the photon NEP (sky, atmosphere, optics)
    detector_nep: float = 4.7e-17   # [W/sqrt(Hz)]
    fknee: float = 0.0              # [Hz]; 0 = white only
    fslope: float = 1.0             # 1/f slope: PSD ∝ 1 + (fknee/|f|)^fslope
    effective_duration: float = 3.0  # [yr] the simulated samples stand for; 0 = no rescaling
    seed: int = 4                   # seed of the noise streams (keyed by band, detector)

    def validate(self, p="noise"):
        """Every key here is a range of ``BOUNDS`` (``SimulationConfig.validate``)."""


ESTIMATORS = ("generic", "fixed-outside", "none", "patch")
CONVOLUTIONS = ("none", "operator", "appendix-b")
PRECONDITIONERS = ("coupled", "stokes", "none")
#: mapmaking.batch_solver: block = one block PCG for the realisations solved together
#: (mapmaking/pcg_block.py) | independent = one PCG each in lockstep (mapmaking/cg.py)
BATCH_SOLVERS = ("block", "independent")


@dataclass
class MapMakingConfig:
    """Reconstruction: sub-frequencies, estimator, resolution, PCG. The number of maps
    per band is ``bands.nrec``."""

    nsub_out: int = 0             # sub-frequencies per band in the reconstruction (0: = bands.nsub)
    rule_out: str = ""            # integration rule of the reconstruction ('': = bands.rule)
    convolution: str = "none"     # none | operator (H_i = sum_j H_ij C_Kij) | appendix-b
    estimator: str = "generic"    # generic: every pixel reached, Planck-like data outside
                                  # the patch | fixed-outside: the patch, the outside fixed
                                  # to the true maps | none: QUBIC alone, every pixel
                                  # reached | patch: QUBIC alone on the patch
    coverage_cut: float = 0.2     # patch = coverage / max > coverage_cut
    planck_noise: bool = True     # noise in the external data
    planck_beam: bool = False     # smooth the external maps by the Planck beam
    seed_planck: int = 7          # seed of the noise of the external data
    bandpass_correction: bool = True  # subtract H (fg_j - <fg>_i) of the foreground model
    tol: float = 1e-8             # relative residual of the PCG
    mc_tol: float = 1e-4          # relative residual of the Monte-Carlo noise solves (noise,
                                  # forecast, fit; validation/pcg_tolerance.py)
    maxiter: int = 500            # largest number of PCG iterations
    preconditioner: str = "coupled"  # coupled: per-pixel (3 nrec)² blocks of a band | stokes:
                                  # per-map 3x3 (I, Q, U) blocks | none ('block', true and
                                  # false are read as stokes, coupled and none)
    checkpoint_every: int = 10    # PCG iterations between checkpoints
    batch: int = 0                # Monte-Carlo systems solved together (0: from memory)
    batch_solver: str = "block"   # block: one block PCG over them (fewer iterations; each
                                  # map equal to its single solve within mc_tol) |
                                  # independent: one PCG each (bit-identical to single)
    deflation: int = 0            # Ritz vectors of a Monte-Carlo's first solve deflating
                                  # the later ones (0: off; ~10 % fewer iterations, less
                                  # than its cost); single solves are never deflated
    group_size: int = 0           # MPI ranks per Monte-Carlo realisation group (0: all the
                                  # ranks in one group; qubic_cl/parallel.py)

    def validate(self, p="mapmaking"):
        _require(self.rule_out in ("", "trapezoid", "midpoint"), f"{p}.rule_out",
                 "must be '', 'trapezoid' or 'midpoint'", self.rule_out)
        _require(self.convolution in CONVOLUTIONS, f"{p}.convolution",
                 f"must be one of {CONVOLUTIONS}", self.convolution)
        _require(self.preconditioner in PRECONDITIONERS, f"{p}.preconditioner",
                 f"must be one of {PRECONDITIONERS}", self.preconditioner)
        _require(self.estimator in ESTIMATORS, f"{p}.estimator",
                 f"must be one of {ESTIMATORS}", self.estimator)
        _require(self.batch_solver in BATCH_SOLVERS, f"{p}.batch_solver",
                 f"must be one of {BATCH_SOLVERS}", self.batch_solver)
        _require(not (self.deflation and self.batch_solver == "block"), f"{p}.deflation",
                 "needs mapmaking.batch_solver = 'independent' (the block PCG has no "
                 "deflation)", self.deflation)


#: analysis.covariance (qubic_cl.analysis.covmat): paper = the reference's recipe (MC noise +
#: sample variance at f_sky 0.015, np.linalg.pinv); mc = the same, Cholesky, refused unless
#: positive definite (nreal >> vector size), f_sky = analysis.fsky; knox = analytic Gaussian;
#: namaster = NaMaster's Gaussian covariance with the mask's mode coupling
#: (qubic_cl.analysis.namaster_covariance)
COVARIANCES = ("mc", "knox", "paper", "namaster")
NOISE_COVARIANCES = ("full", "ell", "diag")
PLANCK_CHANNELS = (30, 44, 70, 100, 143, 217, 353)


@dataclass
class AnalysisConfig:
    """Spectra, likelihood and the four-case forecast (spec 8).

    Used by ``qubic-cl fit`` and ``qubic-cl forecast`` (``qubic_cl.workflows.forecast``).
    """

    nreal: int = 20               # noise Monte-Carlo realisations per nrec (20 in the paper's fit)
    aposize: float = 10.0         # C1 apodisation of the patch mask [deg]
    mask_cut: float = 0.0         # spectra mask: coverage / max > mask_cut (spec 8.1);
                                  # 0: the map-making patch (coverage_cut, as the current
                                  # reference code); 0.2 in the paper-era spectra
    nlb: int = 30                 # bin width Delta_ell
    lmin: float = 40.0            # smallest ell_eff kept
    lmax: int = 0                 # end of the binned range (0: 2 nside)
    # HFI maps of cases 3, 4 [GHz]
    planck_channels: list = field(default_factory=lambda: [100, 143, 217, 353])
    planck_beam: bool = False     # smooth the Planck-like maps by their beams
                                  # (then beam-equalised pairs)
    nrec_spectral_imaging: int = 2   # maps per physical band in case 4
    covariance: str = "knox"      # knox: analytic (positive definite at any nreal; the
                                  # default since mc needs nreal > the 48-576 elements of
                                  # the data vectors) | mc: MC noise + sample variance |
                                  # paper: the reference's (fsky 0.015, pinv) |
                                  # namaster: NaMaster's Gaussian covariance (mask mode
                                  # coupling, purified B; any nreal); COVARIANCES
    noise_covariance: str = "full"   # full | ell | diag (parts of the MC noise covariance kept)
    hartlap: bool = False         # mc only: scale C⁻¹ by (nreal - n - 2)/(nreal - 1), the
                                  # Hartlap factor that debiases the inverse of a MC covariance
    sample_variance: bool = True  # add the sample variance of the signal to the covariance
    fsky: float = 0.0             # sample-variance f_sky; 0: measured on the apodised mask
                                  # (0.015: paper); ignored by covariance = "paper" (0.015)
    nwalkers: int = 32            # emcee walkers
    nsteps: int = 5000            # emcee steps per walker
    discard: int = 1000           # first steps of each walker dropped (burn-in)
    thin: int = 1                 # keep one step in thin
    seed: int = 11                # emcee seed

    def validate(self, p="analysis"):
        _require(isinstance(self.planck_channels, list) and len(self.planck_channels) >= 1
                 and all(c in PLANCK_CHANNELS for c in self.planck_channels)
                 and len(set(self.planck_channels)) == len(self.planck_channels),
                 f"{p}.planck_channels", f"must be a non-empty list of distinct channels "
                 f"among {list(PLANCK_CHANNELS)} GHz", self.planck_channels)
        _require(self.covariance in COVARIANCES, f"{p}.covariance",
                 f"must be one of {COVARIANCES}", self.covariance)
        _require(self.noise_covariance in NOISE_COVARIANCES, f"{p}.noise_covariance",
                 f"must be one of {NOISE_COVARIANCES}", self.noise_covariance)
        _require(isinstance(self.hartlap, bool), f"{p}.hartlap", "must be true or false",
                 self.hartlap)
        _require(not self.hartlap or (self.covariance == "mc"
                                      and self.noise_covariance == "full"),
                 f"{p}.hartlap", "needs analysis.covariance = 'mc' with noise_covariance = "
                 "'full' (it debiases the inverse of a full Monte-Carlo covariance; 'knox' is "
                 "analytic, 'paper' is the reference's recipe as it is)", self.hartlap)
        _require(not (self.covariance == "namaster" and self.planck_beam),
                 f"{p}.covariance", "'namaster' needs maps of one resolution: set "
                 "analysis.planck_beam = false", self.covariance)
        _require(self.discard < self.nsteps, f"{p}.discard",
                 f"must be an integer in [0, analysis.nsteps = {self.nsteps})", self.discard)
        _require(self.thin <= self.nsteps - self.discard, f"{p}.thin",
                 f"must be an integer in [1, analysis.nsteps - analysis.discard = "
                 f"{self.nsteps - self.discard}] (a larger one keeps no sample)", self.thin)


@dataclass
class ScanConfig:
    """The skies of ``qubic-cl scan`` beyond one MBB: the parameter each takes (the other
    sky keys are the configuration's)."""

    beta_d_std: float = 0.1       # varying-beta: pixel rms of the beta_d field, in (0, 1]
                                  # (a round value of the order of the scatter of beta_d
                                  # on the sky that Planck reports)
    decorrelation_ratio: float = 0.98  # decorrelated: the 217x353 GHz correlation ratio R
                                  # of the dust maps, in (0, 1) (Planck 2018 XI measures
                                  # R consistent with 1; 0.98 is about its lower bound)
    covariance: str = "namaster"  # the covariance of the scan's fits: namaster | knox
                                  # (both need only the mean noise spectra; namaster is
                                  # the closer to the Monte-Carlo, validation/README.md)

    def validate(self, p="scan"):
        _require(self.covariance in ("namaster", "knox"), f"{p}.covariance",
                 "must be 'namaster' or 'knox' (a Monte-Carlo covariance of the scan's data "
                 "vectors does not converge with a few tens of realisations)", self.covariance)


@dataclass
class CMMConfig:
    """Component map-making (``qubic-cl cmm``): the components solved for, the fit of the
    dust spectral index β_d and its PCG (docs/cmm.md)."""

    components: list = field(default_factory=lambda: ["cmb", "dust"])  # components solved
                                  # for, among CMM_COMPONENTS; the files list the CMB first
    beta_start: float = 1.54      # β_d the fit starts from, in the physical range [0.5, 3]
    nside_beta: int = 0           # HEALPix nside of the β_d map fitted (0: one β_d over the
                                  # patch); a power of 2 <= nside
    mixing: str = "parametric"    # parametric: the MBB of β_d (T_d = sky.T_d fixed) | blind:
                                  # the mixing matrix fitted entry by entry; CMM_MIXINGS
    beta_tol: float = 1e-3        # the fit stops when its next step would move β_d by less
    beta_step: float = 0.1        # first trial offset of β_d from beta_start
    max_outer: int = 30           # most trial β_d (outer steps, one PCG each)
    tol: float = 1e-8             # relative residual of each PCG
    maxiter: int = 1000           # largest number of iterations of each PCG

    def validate(self, p="cmm"):
        comps = self.components
        _require(isinstance(comps, list) and len(comps) >= 1
                 and all(c in CMM_COMPONENTS for c in comps)
                 and len(set(comps)) == len(comps), f"{p}.components",
                 f"must be a non-empty list of distinct components among "
                 f"{list(CMM_COMPONENTS)}", comps)
        _require(self.nside_beta & (self.nside_beta - 1) == 0, f"{p}.nside_beta",
                 "must be 0 or a power of 2", self.nside_beta)
        _require(self.mixing in CMM_MIXINGS, f"{p}.mixing", f"must be one of {CMM_MIXINGS}",
                 self.mixing)
        _require(self.mixing == "parametric" or self.nside_beta == 0, f"{p}.nside_beta",
                 "must be 0 with cmm.mixing = 'blind' (a blind mixing matrix has no β_d)",
                 self.nside_beta)


_SECTIONS = {"instrument": InstrumentConfig, "bands": BandConfig, "pointing": PointingConfig,
             "sky": SkyConfig, "noise": NoiseConfig, "mapmaking": MapMakingConfig,
             "analysis": AnalysisConfig, "scan": ScanConfig, "cmm": CMMConfig}


@dataclass
class SimulationConfig:
    """A full simulation: top-level keys plus one table per section."""

    nside: int = 256              # HEALPix resolution of every map
    precision: str = "float32"    # float32 or float64, used everywhere
    output: str = "qubic_cl_output"  # output folder (--out replaces it)
    instrument: InstrumentConfig = field(default_factory=InstrumentConfig)
    bands: BandConfig = field(default_factory=BandConfig)
    pointing: PointingConfig = field(default_factory=PointingConfig)
    sky: SkyConfig = field(default_factory=SkyConfig)
    noise: NoiseConfig = field(default_factory=NoiseConfig)
    mapmaking: MapMakingConfig = field(default_factory=MapMakingConfig)
    analysis: AnalysisConfig = field(default_factory=AnalysisConfig)
    scan: ScanConfig = field(default_factory=ScanConfig)
    cmm: CMMConfig = field(default_factory=CMMConfig)

    def validate(self):
        _check_types(self, "")
        _require(self.nside & (self.nside - 1) == 0, "nside",
                 "must be a power of 2 in [1, 8192]", self.nside)
        _require(self.precision in ("float32", "float64"), "precision",
                 "must be 'float32' or 'float64'", self.precision)
        for name in _SECTIONS:
            getattr(self, name).validate(name)
        m = self.mapmaking
        nsub_out = m.nsub_out or self.bands.nsub
        _require(nsub_out % self.bands.nrec == 0, "mapmaking.nsub_out",
                 f"must be a multiple of bands.nrec = {self.bands.nrec}", nsub_out)
        _require((m.rule_out or self.bands.rule) == "midpoint" or nsub_out >= 2,
                 "mapmaking.nsub_out", "must be >= 2 with the trapezoid rule", nsub_out)
        a = self.analysis
        _require(a.lmax <= 3 * self.nside - 1, "analysis.lmax",
                 f"must be <= 3 nside - 1 = {3 * self.nside - 1}", a.lmax)
        _require(not (a.covariance == "namaster" and m.convolution != "none"),
                 "analysis.covariance", "'namaster' needs maps of one resolution: "
                 f"mapmaking.convolution = {m.convolution!r} gives each sub-band its own "
                 "(use 'none')", a.covariance)
        _require(a.mask_cut == 0 or a.mask_cut >= m.coverage_cut, "analysis.mask_cut",
                 f"must be 0 or in [mapmaking.coverage_cut = {m.coverage_cut}, 1): the "
                 "spectra mask lies inside the reconstructed patch", a.mask_cut)
        _require(self.cmm.nside_beta <= self.nside, "cmm.nside_beta",
                 f"must be 0 or a power of 2 <= nside = {self.nside}", self.cmm.nside_beta)
        return self

    # --- TOML ------------------------------------------------------------------------
    @classmethod
    def from_dict(cls, d: dict) -> SimulationConfig:
        d = dict(d)
        kw = {}
        for name, sec in _SECTIONS.items():
            sub = d.pop(name, {})
            if not isinstance(sub, dict):
                raise ConfigError(f"{name}: must be a table")
            kw[name] = _build(sec, sub, name)
        top = {f.name for f in dataclasses.fields(cls)} - set(_SECTIONS)
        unknown = set(d) - top
        if unknown:
            raise ConfigError(f"unknown top-level key(s): {', '.join(sorted(unknown))}")
        cfg = cls(**kw, **d)
        _check_types(cfg, "")
        return cfg

    @classmethod
    def from_toml(cls, path) -> SimulationConfig:
        return cls.from_dict(_read_toml(Path(path)))

    @classmethod
    def load(cls, path=None, overrides=(), base: dict | None = None,
             output: str | None = None) -> SimulationConfig:
        """The validated configuration of a TOML file (or of ``base``, a dict of the
        same layout, or the defaults) with ``overrides`` applied.

        overrides : iterable of ``"dotted.key=value"`` strings, the value in TOML
        syntax (a bare word is taken as a string), e.g. ``"bands.nsub=4"``,
        ``'mapmaking.estimator="none"'``. output : replaces ``output`` if given.
        """
        d = dict(base or {})
        if path is not None:
            if base is not None:
                raise ConfigError("give a config file or a base configuration, not both")
            d = _read_toml(Path(path))
        apply_overrides(d, overrides)
        cfg = cls.from_dict(d)
        if output:
            cfg.output = str(output)
        return cfg.validate()

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def to_toml(self) -> str:
        d = self.to_dict()
        lines = ["# qubic_cl simulation configuration (qubic-cl init); any key may be omitted", ""]
        for k, v in d.items():
            if not isinstance(v, dict):
                lines.append(f"{k} = {_toml_value(v)}")
        for k, v in d.items():
            if isinstance(v, dict):
                lines += ["", f"[{k}]"] + [f"{kk} = {_toml_value(vv)}" for kk, vv in v.items()]
        return "\n".join(lines) + "\n"


def _read_toml(path: Path) -> dict:
    """The tables of a configuration file; an empty file (no key at all) is refused, since
    it would silently run the full-scale default."""
    if not path.is_file():
        raise ConfigError(f"config: file not found: {path}")
    try:
        with open(path, "rb") as f:
            d = tomllib.load(f)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config: {path} is not valid TOML ({exc})") from exc
    except UnicodeDecodeError as exc:
        raise ConfigError(f"config: {path} is not a text (UTF-8 TOML) file ({exc.reason} "
                          f"at byte {exc.start})") from None
    if not d:
        raise ConfigError(f"config: {path} has no key (an empty file would run the "
                          "full-scale default: `qubic-cl init` writes a complete one)")
    return d


def apply_overrides(d: dict, overrides) -> dict:
    """Set each ``"dotted.key=value"`` of ``overrides`` in the nested dict ``d`` (in
    place; the value parsed as TOML, else kept as a bare string; an inline table,
    ``sky={r=0.1}``, sets the keys it names and keeps the others); returns ``d``."""
    for item in overrides or ():
        key, sep, value = item.partition("=")
        if not sep:
            raise ConfigError(f"--set {item!r}: expected key=value")
        try:
            v = tomllib.loads(f"v = {value}")["v"]
        except tomllib.TOMLDecodeError:
            v = value
        *parents, leaf = key.strip().split(".")
        node = d
        for p in parents:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise ConfigError(f"--set {item!r}: {p} is not a table")
        if isinstance(v, dict) and isinstance(node.get(leaf), dict):
            node[leaf] = {**node[leaf], **v}     # an inline table sets the keys it names
        else:
            node[leaf] = v
    return d


#: former key names, refused with the new name: (section, old) -> new
RENAMED = {("mapmaking", "external"): "estimator"}
#: former values still read: (section, key) -> {old value: new value}
LEGACY_VALUES = {("mapmaking", "preconditioner"): {True: "coupled", False: "none",
                                                  "block": "stokes"}}


def _build(sec, sub, name):
    names = {f.name for f in dataclasses.fields(sec)}
    for (section, old), new in RENAMED.items():
        if section == name and old in sub:
            raise ConfigError(f"{name}.{old}: renamed {name}.{new} (same values)")
    for (section, key), table in LEGACY_VALUES.items():
        v = sub.get(key) if section == name else None
        # bool or str: True / False are not confused with 1 / 0
        if isinstance(v, (bool, str)) and any(v == k and type(v) is type(k) for k in table):
            if isinstance(v, str):
                warnings.warn(f"{name}.{key} = {v!r} is read as {table[v]!r}, its name now "
                              "(the same preconditioner)", FutureWarning, stacklevel=3)
            sub = {**sub, key: table[v]}
    unknown = set(sub) - names
    if unknown:
        raise ConfigError(f"{name}: unknown key(s) {', '.join(sorted(unknown))} "
                          f"(accepted: {', '.join(sorted(names))})")
    return sec(**sub)


def _scalar(v, default, name, bounds=None):
    """v checked against the type of ``default`` (TOML's bool / int / float / str), numpy
    scalars accepted, a float finite (``bounds``, its Range, completes the message);
    returns the value as the Python type."""
    if isinstance(v, np.generic):
        v = v.item()
    if isinstance(default, bool):
        ok = isinstance(v, bool)
    elif isinstance(default, int):
        ok = isinstance(v, int) and not isinstance(v, bool)
    elif isinstance(default, float):
        ok = isinstance(v, (int, float)) and not isinstance(v, bool)
        if ok and not math.isfinite(v):
            where = f" in {bounds}" if isinstance(bounds, Range) else ""
            raise ConfigError(f"{name}: must be a finite number{where} (got {v!r})")
        v = float(v) if ok else v
    else:
        ok = isinstance(v, type(default))
    if not ok:
        raise ConfigError(f"{name}: expected {type(default).__name__} (got {v!r})")
    return v


def _check_types(obj, prefix):
    """Check each value against its default's type (TOML gives int / float / str / bool /
    list), the elements of lists against the default's elements, and each number against
    its ``BOUNDS`` (seeds against [0, SEED_MAX])."""
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        name = f"{prefix}{f.name}"
        if dataclasses.is_dataclass(v):
            _check_types(v, name + ".")
            continue
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        bounds = _SEED if f.name.startswith("seed") else BOUNDS.get(name)
        if isinstance(default, list):
            if isinstance(v, tuple):
                v = list(v)
            if not isinstance(v, list):
                raise ConfigError(f"{name}: expected a list (got {v!r})")
            if default:
                v = [_scalar(x, default[0], f"{name}[{i}]",
                             bounds[i] if isinstance(bounds, tuple) and i < len(bounds)
                             else bounds) for i, x in enumerate(v)]
        else:
            v = _scalar(v, default, name, bounds)
        if bounds is not None:
            _check_range(v, bounds, name)
        setattr(obj, f.name, v)


def _check_range(v, bounds, name):
    """Refuse ``v`` (a number, or a list of them) outside ``bounds`` (a Range, or a tuple
    of one Range per element of a list)."""
    if isinstance(v, list):
        if isinstance(bounds, tuple) and len(v) != len(bounds):
            raise ConfigError(f"{name}: must be a list of {len(bounds)} numbers "
                              f"({', '.join(str(b) for b in bounds)}) (got {v!r})")
        for i, x in enumerate(v):
            _check_range(x, bounds[i] if isinstance(bounds, tuple) else bounds,
                         f"{name}[{i}]")
        return
    kind = "an integer" if isinstance(v, int) else "a number"
    _require(v in bounds, name, f"must be {kind} in {bounds}", v)


def _toml_value(v):
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return repr(v)
