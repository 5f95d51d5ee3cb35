"""The ``qubic-cl`` command line: each verb parses its arguments (``cli_parser``), calls
one library function (``qubic_cl.workflows``) and prints what it made; ``qubic-cl --help``
and ``qubic-cl <verb> --help`` list the verbs and their options.
"""
from __future__ import annotations

import contextlib
import functools
import os
import signal
import sys
import threading
import traceback
from pathlib import Path

import numpy as np

from . import folders, parallel
from .cli_parser import UsageError, build_parser, config_from_args
from .config import SimulationConfig
from .device import get_device, list_devices
from .errors import UserError
from .io import save_text
from .workflows.cases import CASES, paper_config, small_config
from .workflows.cmm import cmm_plan, make_cmm
from .workflows.forecast import check_forecast, run_forecast
from .workflows.noise_study import check_noise_study, noise_characterisation
from .workflows.planning import (
    check_realisation_memory,
    forecast_nrecs,
    format_bytes,
    monte_carlo_plan,
)
from .workflows.products import (
    make_reconstruction,
    make_simulation,
    make_spectra,
    simulation_plan,
)
from .workflows.scan import check_scan, run_scan, scan_status

__all__ = ["main", "Interrupted"]

#: the termination signals a command handles as Ctrl-C (those the platform has)
_SIGNALS = tuple(getattr(signal, n) for n in ("SIGTERM", "SIGHUP") if hasattr(signal, n))
#: seconds a rank that failed waits for the others to report before it aborts the job
_PATIENCE = 5.0
#: under MPI, this rank's error or interrupt message, printed once the ranks have agreed
_held_back: list | None = None


class Interrupted(KeyboardInterrupt):
    """A termination signal (SIGTERM, SIGHUP) received while a command runs: raised like
    Ctrl-C's KeyboardInterrupt, so that it ends the command the same way (files finished
    or not started, checkpoints kept, locks released); ``signum`` is the signal."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = int(signum)


def _tell(line: str):
    """One line on stderr; under MPI kept back for :func:`main` to print once."""
    if _held_back is not None:
        _held_back.append(line)
        return
    with contextlib.suppress(OSError):           # a hung-up terminal takes no message
        print(line, file=sys.stderr, flush=True)


def _user_errors(command):
    """The one error wrapper of every command: a user's mistake (a
    :class:`~qubic_cl.errors.UserError`: bad configuration or input, a damaged or foreign
    file, a folder in use, not enough memory, no OpenCL; or an ``OSError`` on a user's
    path: missing, unreadable or unwritable) prints one ``error: ...`` line and exits
    with status 2, without a traceback (``--debug``: with it); Ctrl-C, SIGTERM and SIGHUP
    print one ``interrupted`` line and exit with status 128 + the signal's number (130,
    143, 129). Any other exception is a defect: it keeps its traceback (status 1)."""
    @functools.wraps(command)
    def wrapper(args, **kwargs):
        try:
            return command(args, **kwargs)
        except (UserError, OSError) as exc:
            if getattr(args, "debug", False):
                _tell(traceback.format_exc().rstrip())
            _tell(f"error: {exc}")
            return 2
        except MemoryError:
            _tell("error: out of memory (the estimate of --dry-run was exceeded): reduce "
                  "pointing.npointings, instrument.ndet, nside or bands.nsub")
            return 2
        except KeyboardInterrupt as exc:
            signum = getattr(exc, "signum", signal.SIGINT)
            by = "" if signum == signal.SIGINT else f" by {signal.Signals(signum).name}"
            _tell(f"interrupted{by}: finished files are kept and no file is half-written; "
                  "the same command resumes a reconstruction from its PCG checkpoint, a "
                  "component map-making from its outer steps and a Monte-Carlo from its "
                  "last realisation")
            return 128 + signum
    return wrapper


@contextlib.contextmanager
def _signals_interrupt():
    """SIGTERM and SIGHUP raise :class:`Interrupted` inside the block (in the main thread
    only, where Python runs signal handlers); the earlier handlers are back after it."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        raise Interrupted(signum)

    earlier = {s: signal.signal(s, handler) for s in _SIGNALS}
    try:
        yield
    finally:
        for s, h in earlier.items():
            signal.signal(s, signal.SIG_DFL if h is None else h)


def _print_written(paths, sizes: bool = False):
    print("wrote:")
    for p in paths:
        print(f"  {p}  ({format_bytes(Path(p).stat().st_size)})" if sizes else f"  {p}")


@_user_errors
def _devices(args):
    devs = list_devices()
    dev = get_device()
    chosen = dev.device
    for ip, idv, p, d in devs:
        mark = "*" if d == chosen else " "
        print(f"{mark} [{ip}:{idv}] {p.name.strip()}: {d.name.strip()} "
              f"({d.max_compute_units} CU, {d.global_mem_size / 2**30:.1f} GiB, "
              f"fp64 {'yes' if 'cl_khr_fp64' in d.extensions else 'no'})")
        if d == chosen:
            print(f"    kernels: {dev.describe_kernels()}")
    print("* = the device qubic_cl uses (set PYOPENCL_CTX='<platform>:<device>' or "
          "QUBIC_CL_DEVICE='<name substring>' to choose another; QUBIC_CL_VECTOR_WIDTH "
          "sets the kernels' vector width)")
    return 0


@_user_errors
def _init(args):
    path = Path(args.path)
    if path.exists() and not args.force:
        raise UsageError(f"{path} exists (use --force to overwrite)")
    if args.small and args.paper:
        raise UsageError("give --small or --paper, not both")
    cfg, what = ((small_config(), "the small forecast configuration") if args.small else
                 (paper_config(), "the paper-era production configuration") if args.paper
                 else (SimulationConfig(), "the default configuration"))
    save_text(path, cfg.to_toml())
    print(f"wrote {what} to {path}")
    return 0


@_user_errors
def _simulate(args, then_reconstruct: bool = False):
    """simulate: 0 when done (or after --dry-run)."""
    cfg = config_from_args(args)
    simulation_plan(cfg, measure=args.dry_run, reconstruction=then_reconstruct,
                    ignore_memory=args.ignore_memory, monte_carlo=args.dry_run)
    if args.dry_run:
        return 0
    hint = (" `qubic-cl reconstruct` with the same configuration reconstructs it."
            if args.command == "run" else "")
    made = make_simulation(cfg, force=args.force, progress=not args.quiet,
                           command=f"qubic-cl {args.command}", hint=hint)
    sim = made.value
    print(f"done in {made.seconds:.1f} s; timings: " +
          ", ".join(f"{k} {v:.1f} s" for k, v in sim.timings.items()))
    s = sim.summary()["patch"]
    print(f"patch: centre (l, b) = ({s['center_galactic'][0]:.2f}, "
          f"{s['center_galactic'][1]:.2f}) deg, radius {s['radius']:.1f} deg at coverage > "
          f"{cfg.mapmaking.coverage_cut:g}, fsky {s['fsky']:.4f}")
    _print_written(made.files, sizes=True)
    return 0


@_user_errors
def _reconstruct(args):
    cfg = config_from_args(args)
    made = make_reconstruction(cfg, source=args.input, out=args.recout,
                               force=getattr(args, "force", False), progress=not args.quiet,
                               heartbeat=print if args.quiet else None,
                               ignore_memory=args.ignore_memory,
                               command=f"qubic-cl {args.command}")
    rec = made.value
    print(f"reconstruction ({rec.estimator} estimator, convolution {cfg.mapmaking.convolution})"
          f" in {made.seconds:.1f} s: {rec.niter} PCG iterations, "
          f"{'converged' if rec.converged else 'NOT converged'}")
    rms = rec.residual_rms()
    for i, (nu, fw, b) in enumerate(zip(rec.nus, rec.fwhm, rec.bands)):
        line = f"  map {i}: band {b}, nu {nu / 1e9:.3f} GHz, fwhm {np.degrees(fw):.4f} deg"
        if rms is not None:
            line += "; residual RMS on the patch I/Q/U " + "/".join(
                f"{v:.3g}" for v in rms[i]) + " uK"
        print(line)
    _print_written(made.files)
    return 0


@_user_errors
def _run(args):
    rc = _simulate(args, then_reconstruct=True)
    if rc or args.dry_run:
        return rc
    args.input = None
    args.recout = None
    return _reconstruct(args)


@_user_errors
def _cmm(args):
    """Component map-making of a simulation folder (or, with --dry-run, its plan)."""
    cfg = config_from_args(args)
    if args.dry_run:
        cmm_plan(cfg, source=args.input, out=args.cmmout, force=args.force)
        return 0
    made = make_cmm(cfg, source=args.input, out=args.cmmout, force=args.force,
                    progress=not args.quiet, command=f"qubic-cl {args.command}")
    r = made.value
    beta = ("blind mixing" if r.beta_d is None else f"β_d = {r.beta_d:.5f}"
            if np.ndim(r.beta_d) == 0 else
            f"β_d map at nside {r.nside_beta}: {np.nanmean(r.beta_d):.5f} on average over "
            f"{int(np.isfinite(r.beta_d).sum())} pixels")
    true = "" if r.beta_true is None else f" (sky {r.beta_true:.5f})"
    print(f"component map-making ({', '.join(r.components)}) in {made.seconds:.1f} s: "
          f"{beta}{true}, {'converged' if r.converged else 'NOT converged'}, "
          f"{len(r.history)} outer steps ({r.resumed} done earlier), "
          f"{sum(r.pcg_iterations)} PCG iterations, χ² per sample {r.chi2_per_sample:.6g}")
    rms = r.residual_rms()
    if rms is not None:
        for name, v in zip(r.components, rms):
            print(f"  {name}: residual RMS on the patch I/Q/U "
                  + "/".join(f"{x:.3g}" for x in v) + " uK_CMB")
    _print_written(made.files)
    return 0


@_user_errors
def _spectra(args):
    """BB cross-spectra of the reconstructed maps (D_ℓ) and of their residuals (N_ℓ)."""
    cfg = config_from_args(args)
    made = make_spectra(cfg, source=args.input, out=args.recout, force=args.force,
                        aposize=args.aposize)
    sp, r = made.value, made.value.result
    nmaps = len(r["nus_GHz"])
    print(f"BB cross-spectra of {nmaps} maps ({len(r['pairs'])} pairs), "
          f"{len(r['ell_eff'])} bins from l_eff = {r['ell_eff'][0]:.1f}, in "
          f"{made.seconds:.1f} s (workspaces: {sp.stats.computed} computed, "
          f"{sp.stats.loaded} loaded)")
    for i, nu in enumerate(r["nus_GHz"]):
        print(f"  map {i} ({nu:.2f} GHz) auto D_l^BB [uK^2]: " + " ".join(
            f"{v:.3g}" for v in r["Dl_BB"][i, i][:6]) + " ...")
    _print_written(sp.files)
    return 0


@_user_errors
def _forecast(args):
    """The four-case chain (``forecast``) or one case (``fit --case N``)."""
    cfg = config_from_args(args)
    cases = [args.case] if getattr(args, "case", None) is not None else sorted(CASES)
    out = Path(cfg.output) / "forecast"
    print(f"qubic-cl {args.command}: case(s) {', '.join(map(str, cases))}, nside "
          f"{cfg.nside}, {cfg.instrument.ndet} detectors/band x {cfg.pointing.npointings}"
          f" pointings, {cfg.analysis.nreal} noise realisations, covariance "
          f"'{cfg.analysis.covariance}' -> {out}")
    if not args.ignore_memory:
        check_realisation_memory(cfg, cfg.analysis.nrec_spectral_imaging)
    if args.dry_run:                                 # what the run refuses, refused now
        cases = check_forecast(cfg, cases)
        monte_carlo_plan(cfg, forecast_nrecs(cfg, cases), out, cases)
        return 0
    results = run_forecast(cfg, cases, out, progress=not args.quiet)
    print("sigma(r):")
    for c, f in results.items():
        fis = "-" if f["sigma_r_fisher"] is None else f"{f['sigma_r_fisher']:.4f}"
        print(f"  case {c} ({f['title']}): {f['sigma_r']:.4f} MCMC, {fis}"
              f" Fisher, <r> = {f['posterior']['r']['mean']:+.4f} (paper {f['paper_sigma_r']})")
        for w in f.get("warnings", []):
            print(f"    warning: {w}")
    print(f"wrote {out / 'report.md'}")
    for md in sorted(out.glob("noise_nrec*/noise_budget.md")):
        print(f"noise budget: {md}")
    return 0


@_user_errors
def _noise(args):
    cfg = config_from_args(args)
    out = Path(cfg.output) / "forecast"
    if not args.ignore_memory:
        check_realisation_memory(cfg, max(args.nrec))
    if args.dry_run:                                 # what the run refuses, refused now
        monte_carlo_plan(cfg, check_noise_study(cfg, args.nrec), out)
        return 0
    res = noise_characterisation(cfg, args.nrec, out, progress=not args.quiet)
    _print_written([f for r in res.values() for f in r["files"]])
    return 0


def main(argv=None) -> int:
    """Run one command; its exit status: 0 done, 2 a user's mistake, 128 + the signal's
    number when interrupted (130 Ctrl-C, 143 SIGTERM, 129 SIGHUP).

    Under ``mpirun`` every rank runs the command, rank 0 alone prints its output, and the
    job ends together: the ranks exchange their statuses at the end; the lowest-numbered
    rank that failed prints its message (a traceback for an unexpected error, status 1)
    and every rank exits with its status. A rank that fails while the others still compute
    or wait for it in a collective (they have not reported within 5 s) prints its message,
    releases the job's folder locks and aborts the job (``MPI_Abort`` with its status,
    which Open MPI's ``mpirun`` returns)."""
    args = build_parser().parse_args(argv)
    comm = parallel.world()
    with _signals_interrupt():
        if comm.size == 1:
            return _dispatch(args)
        return _mpi_main(args, comm)


def _mpi_main(args, comm) -> int:
    global _held_back
    control = comm.dup()                  # the end-of-job statuses, apart from the work
    quiet = contextlib.nullcontext()
    if not comm.is_root:                  # logs and progress bars once, by rank 0
        quiet = contextlib.redirect_stdout(open(os.devnull, "w"))  # noqa: SIM115
        if hasattr(args, "quiet"):
            args.quiet = True
    _held_back = message = []
    try:
        with quiet:
            status = _dispatch(args)
    except Exception:
        status = 1
        message.append(traceback.format_exc().rstrip())
    finally:
        _held_back = None
    try:
        statuses = control.statuses(status, patience=_PATIENCE if status else None)
    except KeyboardInterrupt as exc:      # a signal while waiting for the other ranks
        statuses, status = None, 128 + getattr(exc, "signum", signal.SIGINT)
        message = [f"interrupted by {signal.Signals(status - 128).name} while waiting for "
                   "the other ranks"]
    if statuses is None:                  # the others wait for this rank: end them all
        if message:
            _tell("\n".join(message))
        folders.release_held()
        sys.stdout.flush()
        comm.abort(status)
        return status                     # not reached: the abort ends this process too
    first = next((r for r, s in enumerate(statuses) if s), None)
    if first is None:
        return 0
    if first == comm.rank and message:
        _tell("\n".join(message))
    return statuses[first]


@_user_errors
def _scan(args):
    cfg = config_from_args(args)
    points = check_scan(cfg, args.skies, args.nrec)          # refused before any work
    out = Path(cfg.output) / "scan"
    print(f"qubic-cl scan: skies {', '.join(args.skies)} x nrec "
          f"{' '.join(map(str, sorted(set(args.nrec))))}, {cfg.analysis.nreal} noise "
          f"realisations, covariance '{cfg.scan.covariance}' -> {out}")
    if not args.ignore_memory:
        check_realisation_memory(cfg, max(args.nrec))
    if args.dry_run:
        monte_carlo_plan(cfg, sorted({p.nrec for p in points}), out,
                         extra=scan_status(cfg, points, out))
        return 0
    result = run_scan(cfg, args.skies, args.nrec, out, progress=not args.quiet)
    for r in result["rows"]:
        print(f"  {r['sky']:<13} nrec {r['nrec']}: r bias {r['r_bias']:+.4f}, sigma(r) "
              f"{r['sigma_r']:.4f}, total {r['r_total']:.4f}")
    print(f"wrote {out / 'scan.json'}, {out / 'scan.md'}, {out / 'scan.png'}")
    return 0


def _dispatch(args) -> int:
    return {"noise": _noise, "devices": _devices, "init": _init, "simulate": _simulate,
            "reconstruct": _reconstruct, "run": _run, "spectra": _spectra, "cmm": _cmm,
            "fit": _forecast, "forecast": _forecast, "scan": _scan}[args.command](args)


if __name__ == "__main__":
    sys.exit(main())
