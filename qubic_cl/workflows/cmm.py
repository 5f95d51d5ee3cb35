"""Component map-making from a simulation folder (``qubic-cl cmm``): the CMB and dust maps
and the dust spectral index β_d fitted from the TOD of every band, into the folder
``<output>/cmm`` (files in :mod:`qubic_cl.workflows.cmm_files`).

The system is that of :mod:`qubic_cl.cmm` built from the simulation as ``reconstruct``
builds the frequency map-making's: per band the acquisition of the reconstruction's
sub-frequencies (``mapmaking.nsub_out`` / ``rule_out``, default the simulation's) with a
mixing matrix W (the MBB at ``cmm.beta_start``, T_d = ``sky.T_d`` fixed), the TOD as
simulated (no bandpass correction: the mixing matrix models the frequency dependence the
correction removes), the white σ per detector of the simulation and N⁻¹ of the frequency
map-making (``mapmaking.system.inverse_noise``: white, with 1/f when ``noise.fknee`` >
0). The unknowns are every pixel some peak reaches, and as in the frequency map-making's
``generic`` estimator (``mapmaking.estimator``, the default) the Planck-like channel of
each band (143 GHz beside 150, 217 beside 220) constrains them outside the patch
(``mapmaking.coverage_cut``): the sky at the channel's frequency (+ its beam with
``mapmaking.planck_beam``, + its noise with ``mapmaking.planck_noise``, seed
``mapmaking.seed_planck``), weighted 1/σ² outside the patch and 0 inside
(:mod:`qubic_cl.cmm.external`); with ``estimator = "none"``, QUBIC alone. The patch is
also where the residuals are measured. The fit: ``ComponentMapMaker.fit_beta`` for one
β_d over the patch (``cmm.nside_beta = 0``), ``fit_beta_map`` for a β_d map,
``fit_blind`` for a blind mixing matrix.

Every check runs before any work (:func:`cmm_plan` runs them alone, for ``--dry-run``):
the ``[cmm]`` table against the sky it models (:func:`check_cmm`), the configuration
against the simulation's (the sky it was made with included), the output folder (a
finished product is refused unless ``force``; one of another simulation is named). The
outer steps are kept as they are done (``outer_steps/``): a rerun after an interruption
solves only the steps not done yet, bit for bit the same fit.
"""
from __future__ import annotations

import hashlib
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import folders, parallel, provenance
from ..cmm import (
    COMPONENTS,
    ComponentMapMaker,
    ExternalChannel,
    check_components,
    mixing_matrix,
    subfrequency_acquisition,
)
from ..config import ConfigError
from ..errors import UserError
from ..instrument.bands import SubBands
from ..instrument.instrument import QubicInstrument
from ..instrument.planck import CHANNEL, planck_noise, planck_sigma, smooth_to_beam
from ..mapmaking.system import inverse_noise
from ..operators.acquisition import Acquisition
from ..plots import plot_beta_history, plot_maps
from ..scanning import patch_summary
from ..sky.model import cmb_from_config, foreground_templates, sky_at
from ..sky.seds import NU0_DUST
from .cmm_files import CHECKPOINT, PRODUCT_FILES, OuterSteps, write_cmm
from .products import Product, ProductExistsError, load_finished_simulation

__all__ = ["CMMResult", "check_cmm", "cmm_plan", "make_cmm", "true_components"]

#: the precision of the component solve, whatever ``precision`` (the simulation's): in
#: float32 the PCG of the nearly degenerate CMB + dust system reaches ‖r‖/‖b‖ ~ 1e-5, then
#: diverges (the tiny case of tests/workflows/test_cmm.py: χ² per sample 700 after 300
#: iterations at the true β_d, against 0.90 in float64)
SOLVE_DTYPE = np.float64
#: the mapmaking keys component map-making uses (the rest of [mapmaking] is the FMM's)
MAPMAKING_KEYS = ("nsub_out", "rule_out", "coverage_cut", "estimator", "planck_noise",
                  "planck_beam", "seed_planck")
#: the estimators (``mapmaking.estimator``) component map-making follows
ESTIMATORS = ("generic", "none")
#: the advice of a sky key that differs from the simulation's (every sky key must be its
#: value: the truth of the residuals and the checks of :func:`check_cmm` come from it)
_HINT = ("component map-making compares its maps with the sky of the configuration: give "
         "the simulation's own configuration (its config.toml)")


class CMMError(UserError, ValueError):
    """A ``[cmm]`` table the simulated sky does not fit, or a run CMM cannot do."""


@dataclass
class CMMResult:
    """A component map-making fit of a simulation.

    components : names, CMB first; maps : (ncomp, 3, npix) [µK_CMB] (the dust at ν₀ =
    353 GHz), 0 outside ``unknown``; beta_d : float (one over the patch), (12
    nside_beta²,) map (NaN where unconstrained) or None (blind); converged : the fit's
    stopping rule met; history : the outer steps (FitStep); seconds : wall time of the
    fit (this run); resumed : outer steps read back from an interrupted run; mixing :
    {band: W (nsub, ncomp)} of the solution; chi2_per_sample; coverage, seenpix (the
    patch), unknown : (npix,); truth : (ncomp, 3, npix) or None; beta_true : the sky's
    β_d (its mean on the patch for a varying β_d) or None; step_seconds : the seconds of
    each outer step, those of an earlier run for the resumed ones.
    """

    components: tuple
    maps: np.ndarray
    beta_d: float | np.ndarray | None
    converged: bool
    history: list
    seconds: float
    resumed: int
    mixing: dict
    chi2_per_sample: float
    coverage: np.ndarray
    seenpix: np.ndarray
    unknown: np.ndarray
    nside_beta: int = 0
    mode: str = "parametric"
    truth: np.ndarray | None = None
    beta_true: float | None = None
    step_seconds: list = field(default_factory=list)

    @property
    def pcg_iterations(self) -> list:
        return [int(s.niter) for s in self.history]

    def residual_rms(self) -> np.ndarray | None:
        """(ncomp, 3) RMS of maps − truth on the patch [µK_CMB], None without the truth."""
        if self.truth is None:
            return None
        r = (self.maps - self.truth)[..., self.seenpix]
        return np.sqrt(np.mean(r ** 2, axis=-1))

    def record(self) -> dict:
        """The entries of ``cmm.json`` (module ``cmm_files``) but the product, the
        configuration and the versions."""
        rms = self.residual_rms()
        return dict(
            beta_d=_number(self.beta_d),
            converged=bool(self.converged), mode=self.mode, nside_beta=self.nside_beta,
            outer_iterations=len(self.history), pcg_iterations=self.pcg_iterations,
            chi2_per_sample=float(self.chi2_per_sample),
            history=[dict(beta_d=_number(s.beta_d), chi2_per_sample=float(s.chi2_per_sample),
                          niter=int(s.niter), converged=bool(s.converged), seconds=float(t))
                     for s, t in zip(self.history, self.step_seconds)],
            seconds=float(self.seconds), resumed_steps=int(self.resumed),
            components=list(self.components), nu0_dust_GHz=NU0_DUST / 1e9,
            # a β_d map's W (one per region) follows from beta_d: not repeated here
            mixing=None if self.nside_beta > 0 else
            {str(b): np.asarray(W).tolist() for b, W in self.mixing.items()},
            beta_d_true=self.beta_true,
            residual_rms_patch=None if rms is None else
            {c: r.tolist() for c, r in zip(self.components, rms)},
            patch_pixels=int(self.seenpix.sum()), unknown_pixels=int(self.unknown.sum()),
            units="uK_CMB")


def _number(v):
    """A β_d for JSON: None (blind), a float, or a list with null where it is NaN (a
    region without unknowns)."""
    if v is None:
        return None
    v = np.asarray(v, float)
    if v.ndim == 0:
        return float(v) if np.isfinite(v) else None
    return [float(x) if np.isfinite(x) else None for x in v]


def _components(cfg) -> tuple:
    """``cmm.components`` in the order of the files (CMB first)."""
    comps = check_components(cfg.cmm.components)
    return tuple(c for c in COMPONENTS if c in comps)


def check_cmm(cfg) -> None:
    """CMMError, naming the key, when the ``[cmm]`` table does not fit the sky of ``cfg``:
    the sky must have dust (β_d is the dust's), no synchrotron and no beam smoothing (the
    model has neither), and the components must include each component the sky has
    (``"cmb"`` with ``sky.cmb``, ``"dust"``); a CMB component on a sky without CMB is
    allowed (it is fitted to 0). Also under MPI: CMM runs in one process."""
    sky, c = cfg.sky, cfg.cmm
    if parallel.current().size > 1:
        raise CMMError("qubic-cl cmm runs in one process (the component solver has no "
                       "MPI decomposition yet): run it without mpirun")
    if sky.synchrotron:
        raise CMMError("sky.synchrotron: component map-making models the CMB and the dust "
                       "only (cmm.components among cmb, dust): simulate with "
                       "sky.synchrotron = false")
    if not sky.dust:
        raise CMMError("sky.dust: component map-making fits the dust spectral index, and "
                       "this sky has no dust (sky.dust = false): reconstruct it with "
                       "qubic-cl reconstruct")
    if sky.smoothing:
        raise CMMError("sky.smoothing: component map-making models peaks without a beam; "
                       "the simulated sub-maps were smoothed at each sub-frequency's "
                       "resolution: simulate with sky.smoothing = false")
    if cfg.mapmaking.estimator not in ESTIMATORS:
        raise ConfigError(f"mapmaking.estimator: component map-making follows "
                          f"{' or '.join(map(repr, ESTIMATORS))} (Planck-like data outside "
                          f"the patch, or QUBIC alone), not {cfg.mapmaking.estimator!r}")
    missing = [name for name, there in (("dust", True), ("cmb", sky.cmb))
               if there and name not in c.components]
    if missing:
        raise ConfigError(f"cmm.components: the sky has {' and '.join(missing)} "
                          f"(sky.{missing[0]} = true) but the components solved for are "
                          f"{c.components}: add {', '.join(map(repr, missing))}")


def true_components(cfg, components) -> np.ndarray:
    """(ncomp, 3, npix) the sky's components at their reference frequencies [µK_CMB]:
    the CMB realisation of ``[sky]`` (0 without ``sky.cmb``) and the dust at ν₀ = 353 GHz
    (its template, whatever ``sky.dust_model``), as the simulation builds them."""
    out = []
    dust_sky = foreground_templates(cfg)[0] if "dust" in components else None
    for c in components:
        out.append(cmb_from_config(cfg) if c == "cmb" else dust_sky.maps([NU0_DUST])[0])
    return np.stack(out)


def _beta_true(cfg, seenpix):
    """The sky's β_d: the constant one, or the mean of the varying one on the patch."""
    s = cfg.sky
    if s.dust_model != "varying-beta":
        return float(s.beta_d)
    beta = foreground_templates(cfg)[0].beta
    return float(np.mean(np.asarray(beta)[seenpix]))


# --- the checks, the plan ---------------------------------------------------------------

@dataclass
class _Prepared:
    data: object
    out: Path
    product: dict
    fingerprint: str
    resume: int                      # outer steps already in the folder


def _prepare(cfg, source, out, force: bool) -> _Prepared:
    """Every check of a run, in order, writing nothing."""
    check_cmm(cfg)
    source, data = load_finished_simulation(cfg, source)
    _check_sky(cfg, data, source)
    out = Path(cfg.output) / "cmm" if out is None else Path(out)
    if out.exists() and not out.is_dir():
        raise NotADirectoryError(f"CMM folder (--cmmout) {out}: exists and is not a folder")
    made_from = None if data.product is None else data.product["id"]
    product = provenance.product_record(
        "cmm", cfg, {"simulation": made_from},
        extra={k: getattr(cfg.mapmaking, k) for k in MAPMAKING_KEYS})
    h = hashlib.sha1(product["id"].encode())
    for band in cfg.bands.bands:
        tod, sigma = data.tods[band]
        h.update(np.ascontiguousarray(tod, np.float64).tobytes())
        h.update(np.ascontiguousarray(sigma, np.float64).tobytes())
    fingerprint = h.hexdigest()
    resume = 0
    if out.is_dir():
        busy = folders.holder(out, others_only=True)
        if busy is not None:
            raise folders.FolderBusyError(
                f"{out} is in use by another run ({busy.get('command', '?')}, pid "
                f"{busy.get('pid', '?')}); wait for it to end")
        present = [n for n in PRODUCT_FILES if (out / n).is_file()]
        ckpt = out / CHECKPOINT
        if not force:
            records = [out / n for n in present if not n.endswith(".png")]
            theirs = provenance.check_same_product(records, "cmm")
            given = data.product
            provenance.check_input(theirs, out, "simulation", given, source / "tod.h5")
            if present and not ckpt.is_dir():
                raise ProductExistsError(f"{out} holds a component map-making ({present[0]} "
                                         "exists); use --force to replace it, or --cmmout "
                                         "to write elsewhere")
            resume = OuterSteps(ckpt, fingerprint).loaded
        folders.check_replace(out, PRODUCT_FILES if force else (),
                              (CHECKPOINT,) if force else ())
    return _Prepared(data, out, product, fingerprint, resume)


def _check_sky(cfg, data, source):
    """ProvenanceError naming the sky keys whose value differs from the simulation's."""
    for band, a in data.attrs.items():
        theirs = provenance.recorded_config(a)
        if theirs is None:
            continue
        sky = theirs.get("sky", {})
        mine = cfg.to_dict()["sky"]
        provenance.check({f"sky.{k}": v for k, v in mine.items()},
                         {f"sky.{k}": v for k, v in sky.items()},
                         f"{source / 'tod.h5'} (band {band})", {f"sky.{k}": _HINT for k in sky})


def cmm_plan(cfg, source=None, out=None, force: bool = False, log=print) -> dict:
    """The checks of :func:`make_cmm` (the same ones, in the same order) and its plan
    through ``log``; writes nothing. Returns {"out", "resume", "components", "bands"}."""
    prep = _prepare(cfg, source, out, force)
    c, comps = cfg.cmm, _components(cfg)
    _, tods, _, _, pixels = _system(cfg, prep.data, comps)
    _check_determined(len(comps), pixels.size, tods)
    how = ("one β_d over the patch" if c.nside_beta == 0 and c.mixing == "parametric" else
           f"a β_d map at nside {c.nside_beta}" if c.mixing == "parametric" else
           "a blind mixing matrix")
    nsub = cfg.mapmaking.nsub_out or cfg.bands.nsub
    log(f"qubic-cl cmm: components {', '.join(comps)} ({how}), bands {cfg.bands.bands} GHz "
        f"x {nsub} sub-frequencies, {cfg.instrument.ndet} detectors/band x "
        f"{prep.data.pointing.nsamp} samples, nside {cfg.nside}: {len(comps) * 3 * pixels.size}"
        f" unknowns ({pixels.size} pixels reached), solved in float64; "
        + ("QUBIC alone" if cfg.mapmaking.estimator == "none" else
           "Planck-like maps (" + ", ".join(f"{CHANNEL[int(b)]} GHz" for b in cfg.bands.bands)
           + ") outside the patch"))
    log(f"fit: β_d from {c.beta_start} (first step {c.beta_step}, stop at |Δβ| < "
        f"{c.beta_tol}), at most {c.max_outer} outer steps of one PCG each (tol {c.tol:g}, "
        f"at most {c.maxiter} iterations)")
    state = (f"resumes after the {prep.resume} outer step(s) done" if prep.resume else
             "replaces the product there" if force and prep.out.is_dir() else "starts")
    log(f"into {prep.out}: {state}; nothing written (--dry-run)")
    return dict(out=prep.out, resume=prep.resume, components=comps, bands=cfg.bands.bands)


# --- the run ------------------------------------------------------------------------------

def _step_log(calls: list, log):
    """``ComponentMapMaker.on_solve``: record each solve's earlier seconds in ``calls``
    (None: solved by this run) and, with ``log``, a line per outer step."""
    def on_solve(sol, earlier):
        calls.append(earlier)
        if log is not None:
            beta = (f"β_d = {sol.beta_d:.5f}: " if sol.beta_d is not None
                    and np.ndim(sol.beta_d) == 0 else "")
            log(f"  outer step {len(calls)}: {beta}χ² per sample {sol.chi2_per_sample:.6g}, "
                f"{sol.pcg.niter} PCG iterations" + (" (done earlier)" if earlier is not None
                                                      else ""))
    return on_solve


def _patch(cfg, acqs) -> np.ndarray:
    """(npix,) bool: the patch, coverage of the first band > ``mapmaking.coverage_cut`` of
    its maximum (the frequency map-making's)."""
    cov = acqs[0].coverage()
    return cov > cfg.mapmaking.coverage_cut * cov.max()


def external_channels(cfg, seenpix) -> list | None:
    """The Planck-like channels of the ``generic`` estimator (module docstring), None with
    ``mapmaking.estimator = "none"``."""
    m = cfg.mapmaking
    if m.estimator == "none":
        return None
    out = []
    for band in cfg.bands.bands:
        ch = CHANNEL[int(band)]
        maps = sky_at(cfg, [ch * 1e9])[0]
        if m.planck_beam:
            maps = smooth_to_beam(maps, ch)
        if m.planck_noise:
            maps = maps + planck_noise(ch, cfg.nside, m.seed_planck)
        weight = np.where(seenpix[None, :], 0.0,
                          1.0 / planck_sigma(ch, cfg.nside)[:, None] ** 2)
        out.append(ExternalChannel(ch * 1e9, maps, weight, f"Planck {ch} GHz"))
    return out


def _system(cfg, data, comps) -> tuple:
    """Per band of ``cfg``: the mixing acquisition (float64, W the MBB at
    ``cmm.beta_start``), the TOD [W], σ [W] and N⁻¹ of the simulation ``data``; and the
    sorted RING pixels some peak of some band reaches (the unknowns)."""
    acqs, tods, sigmas, invns = [], [], [], []
    seen = np.zeros(12 * cfg.nside ** 2, bool)
    for band in cfg.bands.bands:
        inst = QubicInstrument.from_config(cfg, band)
        sb = SubBands.from_config(cfg, band, reconstruction=True)
        W = mixing_matrix(sb.nu, cfg.cmm.beta_start, cfg.sky.T_d, comps)
        acq = Acquisition(inst, data.pointing, cfg.nside, sb.nu, sb.dnu, mixing=W,
                          dtype=SOLVE_DTYPE)
        tod, sigma = data.tods[band]
        acqs.append(acq)
        tods.append(tod)
        sigmas.append(sigma)
        invns.append(inverse_noise(cfg, np.asarray(sigma, np.float64), data.pointing, acq))
        h = subfrequency_acquisition(acq)
        seen |= np.abs(h.T(np.ones(h.shapeout)).reshape(h.nmap, 3, -1)[:, 0]).sum(0) > 0
    return acqs, tods, sigmas, invns, np.flatnonzero(seen)


def _check_determined(ncomp: int, npix: int, tods) -> None:
    """CMMError when the system has more unknowns than samples: every β_d then fits the
    data (χ² ≈ 0 along a whole null space), so neither β_d nor the maps are determined."""
    nunk, nsamples = ncomp * 3 * npix, sum(np.size(t) for t in tods)
    if nunk >= nsamples:
        raise CMMError(
            f"the component system has {nunk} unknowns ({ncomp} components x I, Q, U x "
            f"{npix} pixels reached) for {nsamples} samples: β_d is not determined; observe "
            "more samples (pointing.npointings, instrument.ndet) or solve for fewer pixels "
            "(nside)")


def _fit(mm, c):
    """The fit of ``cmm.mixing`` / ``cmm.nside_beta``."""
    if c.mixing == "blind":
        return mm.fit_blind(c.beta_start, tol=c.beta_tol, max_outer=c.max_outer)
    if c.nside_beta > 0:
        return mm.fit_beta_map(c.beta_start, nside_beta=c.nside_beta, beta_tol=c.beta_tol,
                               max_outer=c.max_outer)
    return mm.fit_beta(c.beta_start, beta_tol=c.beta_tol, step=c.beta_step,
                       max_outer=c.max_outer)


def make_cmm(cfg, source=None, out=None, force: bool = False, progress: bool = True,
             log=print, command: str = "qubic-cl cmm") -> Product:
    """Component map-making of the simulation in ``source`` (default ``cfg.output``) into
    ``out`` (default ``<cfg.output>/cmm``), holding the folder's lock. Every check first
    (:func:`cmm_plan`); a folder holding a finished product is refused
    (ProductExistsError) unless ``force`` (its files are removed once the new fit is
    done, its outer steps before it starts); one holding the outer steps of an
    interrupted fit of the same simulation and settings resumes after them (they are
    removed once the files are written). ``progress``: a line per outer step."""
    prep = _prepare(cfg, source, out, force)
    data, c, comps = prep.data, cfg.cmm, _components(cfg)
    t0 = time.perf_counter()
    if cfg.precision != "float64":
        log(f"note: the component solve runs in float64 (precision = {cfg.precision!r} is "
            "the simulation's)")
    acqs, tods, sigmas, invns, pixels = _system(cfg, data, comps)
    _check_determined(len(comps), pixels.size, tods)    # before the folder is touched
    mm = ComponentMapMaker(acqs, tods, sigmas, invns, components=comps, T_d=cfg.sky.T_d,
                           pixels=pixels, tol=c.tol, maxiter=c.maxiter,
                           external=external_channels(cfg, _patch(cfg, acqs)))
    calls = []
    mm.on_solve = _step_log(calls, log if progress else None)
    out = folders.output_folder(prep.out, "CMM folder (--cmmout)")
    with folders.claim(out, command, log=log):
        # the outer steps of an earlier fit go with --force; the product stays until the
        # new one is computed
        removed = folders.replace(out, (), (CHECKPOINT,) if force else ())
        steps = mm.steps = OuterSteps(out / CHECKPOINT, prep.fingerprint)
        if steps.loaded:
            log(f"resuming the fit after its {steps.loaded} outer step(s) in "
                f"{out / CHECKPOINT}")
        fit = _fit(mm, c)
        seconds = time.perf_counter() - t0
        coverage = acqs[0].coverage()             # as the frequency map-making's patch
        coverage = coverage / coverage.max()
        seenpix = _patch(cfg, acqs)
        unknown = mm.pixels.mask()
        known = prep.data.true_maps is not None and any(
            provenance.recorded_config(a) is not None for a in data.attrs.values())
        truth = None
        if known:
            truth = np.where(unknown, true_components(cfg, comps), 0.0)
        step_seconds = [t if t is not None else s.seconds
                        for s, t in zip(fit.history, _per_step(calls, fit.history))]
        sol = fit.solution
        result = CMMResult(
            comps, sol.maps, None if c.mixing == "blind" else fit.beta_d, fit.converged,
            fit.history, seconds, steps.loaded,
            dict(zip(cfg.bands.bands, sol.mixing)), sol.chi2_per_sample,
            coverage, seenpix, unknown, c.nside_beta, c.mixing, truth,
            _beta_true(cfg, seenpix) if known else None, step_seconds)
        removed += folders.replace(out, PRODUCT_FILES if force else ())
        if force and removed:
            log(f"removed {len(removed)} file(s) of the earlier component map-making in {out}")
        written = write_cmm(result, cfg, out, prep.product) + _figures(result, cfg, out)
        folders.replace(out, (), (CHECKPOINT,))
    return Product(result, written, seconds, removed)


def _per_step(calls, history):
    """The earlier seconds of each outer step (None: solved by this run), when every
    solve made one step (the constant fit); else None for every step."""
    return calls if len(calls) == len(history) else [None] * len(history)


def _figures(result: CMMResult, cfg, out: Path) -> list:
    """``components.png`` (when the sky is known) and ``beta_history.png`` (when each
    outer step tried one β_d)."""
    written = []
    if result.truth is not None:
        center = patch_summary(result.coverage, cfg.mapmaking.coverage_cut)["center_galactic"]
        titles = ["CMB" if c == "cmb" else f"dust {NU0_DUST / 1e9:.0f} GHz"
                  for c in result.components]
        written.append(plot_maps(out / "components.png", result.truth, result.maps, center,
                                 titles=titles, mask=result.seenpix))
    scalar = [s for s in result.history if s.beta_d is not None and np.ndim(s.beta_d) == 0]
    if scalar and len(scalar) == len(result.history):
        beta_fit = None if result.beta_d is None or np.ndim(result.beta_d) else result.beta_d
        written.append(plot_beta_history(out / "beta_history.png",
                                         [s.beta_d for s in scalar],
                                         [s.chi2_per_sample for s in scalar],
                                         beta_fit=beta_fit, beta_true=result.beta_true))
    return written
