"""The products of ``simulate``, ``reconstruct`` and ``spectra`` in their folders: the
folder lock, the refusal to overwrite a finished product (unless ``force``), the removal
of an earlier product and of the debris of interrupted writes, and the resume of an
interrupted reconstruction from its PCG checkpoint. The command line and Python users go
through the same functions, so the same rules hold for both.

With ``force`` the destructive step comes last: every check first (the inputs, the lock,
``folders.check_replace`` on what would go: a sub-folder another live run holds is
refused before anything is removed), then the computation, then the removal of the
earlier product, then the new files. A failed or interrupted computation leaves the
earlier product whole.

Every function logs through ``log`` (one line per call) and returns what it made with the
paths it wrote; the forecast, the noise study and the scan hold their folders the same
way (``folders.claim``)."""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

from .. import folders, provenance
from ..errors import UserError
from ..mapmaking.files import CHECKPOINT, load_reconstruction, write_reconstruction
from ..mapmaking.files import PRODUCT_FILES as RECONSTRUCTION_FILES
from ..mapmaking.pipeline import estimate_memory, reconstruct
from ..plots import plot_reconstruction
from ..preflight import check_input_files, check_memory
from ..simulation import estimate, load_simulation, run_simulation, write_simulation
from ..simulation.files import DERIVED_FOLDERS
from ..simulation.files import PRODUCT_FILES as SIMULATION_FILES
from ..simulation.throughput import measure_rate
from .planning import batch_size, format_bytes, pcg_iteration_seconds
from .reconstruction_spectra import PRODUCT_FILES as SPECTRA_FILES
from .reconstruction_spectra import reconstruction_spectra

__all__ = ["Product", "ProductExistsError", "load_finished_simulation", "make_reconstruction",
           "make_simulation", "make_spectra", "simulation_plan"]


class ProductExistsError(UserError, ValueError):
    """A folder holds a finished product that the call would overwrite without ``force``."""


@dataclass
class Product:
    """What a product function made: ``value`` (the Simulation, Reconstruction or
    ReconstructionSpectra), ``files`` (the paths written), ``seconds`` (wall time of the
    computation and the writing) and ``removed`` (files and folders of an earlier product
    removed first)."""

    value: object
    files: list
    seconds: float
    removed: list


def simulation_plan(cfg, measure: bool = False, reconstruction: bool = False,
                    ignore_memory: bool = False, monte_carlo: bool = False,
                    log=print) -> dict:
    """The estimate of a simulation (and, with ``reconstruction``, of its reconstruction)
    through ``log``, before anything is allocated; ``measure``: H and Hᵀ timed for a few
    seconds on this machine (``--dry-run``); ``monte_carlo``: the batch a noise
    Monte-Carlo would solve together. ``preflight.PreflightError``, naming the stage, when a
    stage does not fit in the memory available (unless ``ignore_memory``). Returns
    ``simulation.estimate``'s dict."""
    check_input_files(cfg)
    est = estimate(cfg)
    b = cfg.bands
    log(f"qubic-cl simulate: bands {b.bands} GHz, nside {cfg.nside}, {cfg.pointing.strategy} "
        f"pointing ({est['nsamp']} samples), nsub {b.nsub}/band ({b.rule}), nrec {b.nrec}/band, "
        f"{cfg.instrument.ndet} detectors/band, {cfg.precision}")
    log(f"estimate on {est['device']}: {est['evaluations']:.3g} peak evaluations, "
        f"~{est['seconds']:.0f} s at the nominal rate, memory "
        f"~{format_bytes(est['memory_total'])}")
    for k, v in est["memory"].items():
        log(f"    {k:<38} {format_bytes(v)}")
    rate = None
    if measure:
        # the kernels timed for a few seconds: this machine's speed, not the nominal one
        rate = measure_rate(cfg)
        log(f"measured now ({rate['nsamp']} samples, {rate['seconds']:.1f} s): H "
            f"{rate['H'] / 1e6:.0f} M/s, Hᵀ {rate['HT'] / 1e6:.0f} M/s (nominal "
            f"{est['rate'] / 1e6:.0f} M/s): the simulation's H ~"
            f"{est['evaluations'] / rate['H']:.0f} s")
        log(f"kernels: {rate['kernels']}")
    if reconstruction:
        rec_mem = sum(estimate_memory(cfg, est["nsamp"]).values())
        m = cfg.mapmaking
        it = pcg_iteration_seconds(cfg, est, rate)
        how = f"H and Hᵀ at the {'nominal rate' if rate is None else 'measured rates'}"
        log(f"reconstruction memory ~{format_bytes(rec_mem)}; PCG ~{it:.0f} s per iteration "
            f"({how}; a batch of k realisations costs less per realisation), at most "
            f"{m.maxiter} iterations: ≤ {it * m.maxiter / 3600:.1f} h")
        if not ignore_memory:
            check_memory(rec_mem, "the reconstruction")
    if not ignore_memory:
        check_memory(est["memory_total"], "the simulation")
    if monte_carlo:
        how = "from the memory" if cfg.mapmaking.batch == 0 else "set"
        log(f"noise Monte-Carlo: {batch_size(cfg, est['nsamp'])} realisations solved "
            f"together (mapmaking.batch = {cfg.mapmaking.batch}: {how})")
    return est


def make_simulation(cfg, out=None, force: bool = False, progress: bool = True, log=print,
                    command: str = "qubic-cl simulate", hint: str = "") -> Product:
    """Simulate ``cfg`` and write it into ``out`` (default ``cfg.output``), holding the
    folder's lock. A folder that holds a simulation is refused (ProductExistsError) unless
    ``force``, which replaces it and its derived folders (reconstruction/, spectra/): they
    are removed once the new simulation is computed, before it is written (FolderBusyError,
    before any work, when another live run holds one of them); ``hint`` is added to the
    refusal (what the caller's next step would be)."""
    out = folders.output_folder(cfg.output if out is None else out, "output folder (--out)")
    with folders.claim(out, command, log=log):
        present = [p.name for pattern in SIMULATION_FILES for p in sorted(out.glob(pattern))]
        if present and not force:
            if (out / "reconstruction" / CHECKPOINT).is_file():
                hint = (" Its reconstruction was interrupted: `qubic-cl reconstruct` with the "
                        "same configuration resumes it.")
            more = f" and {len(present) - 1} more file(s)" if len(present) > 1 else ""
            raise ProductExistsError(
                f"{out} holds a simulation ({present[0]} exists{more}); use --force to "
                f"replace it (its {' and '.join(f + '/' for f in DERIVED_FOLDERS)} folders "
                "go with it)." + hint)
        files, derived = (SIMULATION_FILES, DERIVED_FOLDERS) if force else ((), ())
        folders.check_replace(out, files, derived)        # refused before any work
        t0 = time.perf_counter()
        sim = run_simulation(cfg, progress=progress)
        # the earlier product goes only now, the last step before the new files
        removed = folders.replace(out, files, derived)
        if force and removed:
            log(f"removed {len(removed)} file(s)/folder(s) of the earlier product in {out}")
        written = write_simulation(sim, out)
    return Product(sim, written, time.perf_counter() - t0, removed)


def load_finished_simulation(cfg, source=None):
    """(folder, SimulationData) of the simulation in ``source`` (default ``cfg.output``),
    refused (FolderBusyError) while another run writes it, and checked against ``cfg``
    (``SimulationData.check_config``): the input of the stages made from a simulation."""
    source = Path(cfg.output if source is None else source)
    busy = folders.holder(source, others_only=True)
    if busy is not None:
        raise folders.FolderBusyError(f"{source} is being written by another run "
                                      f"({busy.get('command', '?')}, pid {busy.get('pid')})")
    data = load_simulation(source, bands=cfg.bands.bands)
    data.check_config(cfg)
    return source, data


def make_reconstruction(cfg, source=None, out=None, force: bool = False,
                        progress: bool = True, heartbeat=None, ignore_memory: bool = False,
                        log=print, command: str = "qubic-cl reconstruct") -> Product:
    """Reconstruct the simulation in ``source`` (default ``cfg.output``) into ``out``
    (default ``<cfg.output>/reconstruction``), holding the output folder's lock. The
    simulation must have been made with ``cfg`` (``SimulationData.check_config``) and not
    be being written by another run. A folder holding a finished reconstruction is refused
    (ProductExistsError) unless ``force`` (the earlier files are removed once the new
    reconstruction is computed, its PCG checkpoint before the solve); one holding an
    interrupted reconstruction's PCG checkpoint is resumed from it (the checkpoint is
    removed once the files are written)."""
    source, data = load_finished_simulation(cfg, source)
    if not ignore_memory:
        check_memory(sum(estimate_memory(cfg, data.pointing.nsamp).values()),
                     "the reconstruction")
    out = Path(cfg.output) / "reconstruction" if out is None else Path(out)
    out = folders.output_folder(out, "reconstruction folder (--recout)")
    with folders.claim(out, command, log=log):
        ckpt = out / CHECKPOINT
        present = [p.name for p in map(out.joinpath, RECONSTRUCTION_FILES) if p.is_file()]
        if present and not force and not ckpt.exists():
            raise ProductExistsError(f"{out} holds a reconstruction ({present[0]} exists); "
                                     "use --force to replace it, or --recout to write "
                                     "elsewhere")
        files = RECONSTRUCTION_FILES if force else ()
        folders.check_replace(out, files)
        # the debris of interrupted writes, and with --force the earlier solve's
        # checkpoint (which the PCG would otherwise resume); the earlier product stays
        # until the new one is computed
        removed = folders.replace(out, (CHECKPOINT,) if force else ())
        if ckpt.exists():
            log(f"resuming the PCG from its checkpoint {ckpt}")
        t0 = time.perf_counter()
        rec = reconstruct(cfg, data.pointing, data.tods, data.true_maps, checkpoint=ckpt,
                          progress=progress, heartbeat=heartbeat)
        removed += folders.replace(out, files)           # the last step before the writes
        if force and removed:
            log(f"removed {len(removed)} file(s) of the earlier reconstruction in {out}")
        made_from = None if data.product is None else data.product["id"]
        written = (write_reconstruction(rec, cfg, out, simulation=made_from)
                   + plot_reconstruction(rec, cfg, out))
        ckpt.unlink(missing_ok=True)
    return Product(rec, written, time.perf_counter() - t0, removed)


def make_spectra(cfg, source=None, out=None, force: bool = False, aposize=None,
                 log=print, command: str = "qubic-cl spectra") -> Product:
    """BB cross-spectra (D_ℓ) of the reconstruction in ``source`` (default
    ``<cfg.output>/reconstruction``) and of its residuals (N_ℓ), into ``out`` (default
    ``<cfg.output>/spectra``), with the binning of ``cfg.analysis`` and the apodisation
    ``aposize`` [deg] (default ``analysis.aposize``), holding the folder's lock. Earlier
    spectra are refused (ProductExistsError) unless ``force``, which removes them once the
    new ones are computed (the cached NaMaster workspaces are kept)."""
    rec_folder = Path(cfg.output) / "reconstruction" if source is None else Path(source)
    rec = load_reconstruction(rec_folder)
    if source is None and (Path(cfg.output) / "tod.h5").is_file():
        # the reconstruction of the simulation folder must be of its simulation
        tod = Path(cfg.output) / "tod.h5"
        provenance.check_input(rec.product, rec_folder, "simulation",
                               provenance.read_product(tod), tod)
    out = Path(cfg.output) / "spectra" if out is None else Path(out)
    out = folders.output_folder(out, "spectra folder (--recout)")
    with folders.claim(out, command, log=log):
        present = [n for n in SPECTRA_FILES if (out / n).is_file()]
        if present and not force:
            raise ProductExistsError(f"{out} holds spectra ({', '.join(present)}); use "
                                     "--force to replace them (the cached workspaces are "
                                     "kept)")
        folders.check_replace(out, SPECTRA_FILES)
        removed = []
        t0 = time.perf_counter()
        a = cfg.analysis
        # the earlier spectra go once the new ones are computed, before they are written
        sp = reconstruction_spectra(
            rec, out, aposize_deg=a.aposize if aposize is None else aposize, nlb=a.nlb,
            lmin=a.lmin, lmax=a.lmax,
            before_write=lambda: removed.extend(folders.replace(out, SPECTRA_FILES)))
    return Product(sp, sp.files, time.perf_counter() - t0, removed)
