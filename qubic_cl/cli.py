"""The ``qubic-cl`` command line.

    qubic-cl devices                       OpenCL devices, '*' = the one used
    qubic-cl init [config.toml]            write the default configuration for editing
    qubic-cl simulate [config.toml]        simulate (built-in default without a file)
        --set key=value (dotted, TOML value; repeatable), --out DIR, --force,
        --dry-run (memory and time estimate only), --quiet
    qubic-cl reconstruct [config.toml]     map-making from what simulate wrote (or from
        --input DIR holding tod.h5 + pointing.h5 [+ true_maps_<band>.fits])
    qubic-cl run [config.toml]             simulate, then reconstruct
    qubic-cl spectra [config.toml]         NaMaster BB cross-spectra of the reconstructed
        maps and of their residuals (<out>/reconstruction → <out>/spectra)
    qubic-cl fit [config.toml] --case N    the paper's case N (1-4): noise Monte-Carlo,
        spectra, emcee posterior and Fisher sigma(r) (resumable; <out>/forecast/case<N>)
    qubic-cl forecast [config.toml]        the four cases and the report
        (<out>/forecast/report.md); --small: the built-in small configuration
    qubic-cl noise [config.toml] --nrec 2 3 4 5   noise C(theta) and Stokes x sub-band
        correlations from the noise Monte-Carlo (<out>/forecast/noise_nrec<n>)
"""
from __future__ import annotations

import argparse
import contextlib
import functools
import os
import sys
import time
from pathlib import Path

from . import parallel

__all__ = ["main"]


class _UserError(Exception):
    """Raised by a command to stop with a message and exit status 2."""


def _user_errors(command):
    """The one error wrapper of every command: a user's mistake (bad configuration or
    input, a missing, damaged or unwritable file, a folder in use, not enough memory)
    prints one ``error: ...`` line and exits with status 2, without a traceback; Ctrl-C
    prints one line and exits with status 130."""
    @functools.wraps(command)
    def wrapper(args):
        from .config import ConfigError
        from .device import NoOpenCLError
        try:
            return command(args)
        except (_UserError, ConfigError, ValueError, OSError, NoOpenCLError) as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        except MemoryError:
            print("error: out of memory (the estimate of --dry-run was exceeded): reduce "
                  "pointing.npointings, instrument.ndet, nside or bands.nsub",
                  file=sys.stderr)
            return 2
        except KeyboardInterrupt:
            print("interrupted: finished files are kept and no file is half-written; "
                  "the same command resumes a reconstruction from its PCG checkpoint and a "
                  "Monte-Carlo from its last realisation", file=sys.stderr)
            return 130
    return wrapper


def _config(args):
    """The validated configuration of a command: its file (or ``--small``, or the
    built-in default), the ``--set`` overrides and ``--out``."""
    from .config import SimulationConfig
    base = None
    small, paper = getattr(args, "small", False), getattr(args, "paper", False)
    if small or paper:
        if args.config or (small and paper):
            raise _UserError("give one of: a config file, --small, --paper")
        from .analysis.cases import paper_config, small_config
        base = (small_config() if small else paper_config()).to_dict()
    sets = list(args.set or ())
    if getattr(args, "group_size", None) is not None:
        sets.append(f"mapmaking.group_size={args.group_size}")
    return SimulationConfig.load(args.config, sets, base=base,
                                 output=getattr(args, "out", None))


def _fmt_bytes(n):
    return f"{n / 2**30:.2f} GiB" if n >= 2**30 else f"{n / 2**20:.1f} MiB"


def _fmt_duration(seconds: float) -> str:
    """'42 s', '25 min' or '3.6 h'."""
    if seconds < 120:
        return f"{seconds:.0f} s"
    return f"{seconds / 60:.0f} min" if seconds < 7200 else f"{seconds / 3600:.1f} h"


def _print_written(paths, sizes: bool = False):
    print("wrote:")
    for p in paths:
        print(f"  {p}  ({_fmt_bytes(Path(p).stat().st_size)})" if sizes else f"  {p}")


@_user_errors
def _devices(args):
    from .device import get_device, list_devices
    devs = list_devices()
    chosen = get_device().device
    for ip, idv, p, d in devs:
        mark = "*" if d == chosen else " "
        print(f"{mark} [{ip}:{idv}] {p.name.strip()}: {d.name.strip()} "
              f"({d.max_compute_units} CU, {d.global_mem_size / 2**30:.1f} GiB, "
              f"fp64 {'yes' if 'cl_khr_fp64' in d.extensions else 'no'})")
    print("* = the device qubic_cl uses (set PYOPENCL_CTX='<platform>:<device>' or "
          "QUBIC_CL_DEVICE='<name substring>' to choose another)")
    return 0


@_user_errors
def _init(args):
    from .config import SimulationConfig
    from .io import save_text
    path = Path(args.path)
    if path.exists() and not args.force:
        raise _UserError(f"{path} exists (use --force to overwrite)")
    if args.small and args.paper:
        raise _UserError("give --small or --paper, not both")
    if args.small:
        from .analysis.cases import small_config
        cfg, what = small_config(), "the small forecast configuration"
    elif args.paper:
        from .analysis.cases import paper_config
        cfg, what = paper_config(), "the paper-era production configuration"
    else:
        cfg, what = SimulationConfig(), "the default configuration"
    save_text(path, cfg.to_toml())
    print(f"wrote {what} to {path}")
    return 0


def _check_memory(args, need: int, what: str):
    if not getattr(args, "ignore_memory", False):
        from .preflight import check_memory
        check_memory(need, what)


def _check_realisation_memory(args, cfg, nrec: int):
    """Memory check of one Monte-Carlo realisation (simulation and reconstruction held
    together) with ``nrec`` maps per band."""
    import copy

    from .config import ConfigError
    from .mapmaking.pipeline import estimate_memory
    from .simulation import estimate
    if getattr(args, "ignore_memory", False):
        return
    c = copy.deepcopy(cfg)
    c.bands.nrec = nrec
    try:
        est = estimate(c)
    except ConfigError:            # an nrec the configuration cannot take: said later
        return
    need = est["memory_total"] + sum(estimate_memory(c, est["nsamp"]).values())
    _check_memory(args, need, f"one realisation (nrec {nrec})")


def _pcg_iteration_seconds(cfg, est: dict, rate: dict | None = None) -> float:
    """Seconds of one PCG iteration of one system (an H and an Hᵀ over the
    reconstruction's sub-frequencies): at the rates ``rate`` measured by
    ``simulation.throughput.measure_rate``, or without them at ``est``'s nominal one."""
    evals = est["evaluations"] * (cfg.mapmaking.nsub_out or cfg.bands.nsub) / cfg.bands.nsub
    if rate is None:
        return 2 * evals / est["rate"]
    return evals / rate["H"] + evals / rate["HT"]


def _simulate_steps(args, then_reconstruct: bool = False):
    """simulate: 0 when done (or after --dry-run)."""
    from . import folders
    from .preflight import check_input_files
    from .simulation import estimate, run_simulation, write_simulation
    from .simulation.files import DERIVED_FOLDERS, PRODUCT_FILES
    cfg = _config(args)
    check_input_files(cfg)
    est = estimate(cfg)
    b = cfg.bands
    print(f"qubic-cl simulate: bands {b.bands} GHz, nside {cfg.nside}, {cfg.pointing.strategy} "
          f"pointing ({est['nsamp']} samples), nsub {b.nsub}/band ({b.rule}), nrec {b.nrec}/band, "
          f"{cfg.instrument.ndet} detectors/band, {cfg.precision}")
    print(f"estimate on {est['device']}: {est['evaluations']:.3g} peak evaluations, "
          f"~{est['seconds']:.0f} s at the nominal rate, memory "
          f"~{_fmt_bytes(est['memory_total'])}")
    for k, v in est["memory"].items():
        print(f"    {k:<38} {_fmt_bytes(v)}")
    rate = None
    if args.dry_run:
        # the kernels timed for a few seconds: this machine's speed, not the nominal one
        from .simulation.throughput import measure_rate
        rate = measure_rate(cfg)
        print(f"measured now ({rate['nsamp']} samples, {rate['seconds']:.1f} s): H "
              f"{rate['H'] / 1e6:.0f} M/s, Hᵀ {rate['HT'] / 1e6:.0f} M/s (nominal "
              f"{est['rate'] / 1e6:.0f} M/s): the simulation's H ~"
              f"{est['evaluations'] / rate['H']:.0f} s")
    if then_reconstruct:
        from .mapmaking.pipeline import estimate_memory
        rec_mem = sum(estimate_memory(cfg, est["nsamp"]).values())
        m = cfg.mapmaking
        it = _pcg_iteration_seconds(cfg, est, rate)
        how = f"H and Hᵀ at the {'nominal rate' if rate is None else 'measured rates'}"
        print(f"reconstruction memory ~{_fmt_bytes(rec_mem)}; PCG ~{it:.0f} s per iteration "
              f"({how}; a batch of k realisations costs less per realisation), at most "
              f"{m.maxiter} iterations: ≤ {it * m.maxiter / 3600:.1f} h")
        _check_memory(args, rec_mem, "the reconstruction")
    _check_memory(args, est["memory_total"], "the simulation")
    if args.dry_run:
        from .mapmaking.pipeline import batch_size
        how = "from the memory" if cfg.mapmaking.batch == 0 else "set"
        print(f"noise Monte-Carlo: {batch_size(cfg, est['nsamp'])} realisations solved "
              f"together (mapmaking.batch = {cfg.mapmaking.batch}: {how})")
        return 0
    out = folders.output_folder(cfg.output, "output folder (--out)")
    with folders.claim(out, f"qubic-cl {args.command}"):
        present = [p.name for pattern in PRODUCT_FILES for p in sorted(out.glob(pattern))]
        if present and not args.force:
            hint = ""
            if (out / "reconstruction" / "pcg_state.npz").is_file():
                hint = (" Its reconstruction was interrupted: `qubic-cl reconstruct` with the "
                        "same configuration resumes it.")
            elif args.command == "run":
                hint = " `qubic-cl reconstruct` with the same configuration reconstructs it."
            more = f" and {len(present) - 1} more file(s)" if len(present) > 1 else ""
            raise _UserError(f"{out} holds a simulation ({present[0]} exists{more}); use "
                             "--force to replace it (its "
                             f"{' and '.join(f + '/' for f in DERIVED_FOLDERS)} folders go "
                             "with it)." + hint)
        removed = folders.replace(out, PRODUCT_FILES if args.force else (),
                                  DERIVED_FOLDERS if args.force else ())
        if removed:
            print(f"removed {len(removed)} file(s)/folder(s) of the earlier product in {out}")
        t0 = time.perf_counter()
        sim = run_simulation(cfg, progress=not args.quiet)
        written = write_simulation(sim, out)
    print(f"done in {time.perf_counter() - t0:.1f} s; timings: " +
          ", ".join(f"{k} {v:.1f} s" for k, v in sim.timings.items()))
    s = sim.summary()["patch"]
    print(f"patch: centre (l, b) = ({s['center_galactic'][0]:.2f}, "
          f"{s['center_galactic'][1]:.2f}) deg, radius {s['radius']:.1f} deg at coverage > "
          f"{cfg.mapmaking.coverage_cut:g}, fsky {s['fsky']:.4f}")
    _print_written(written, sizes=True)
    return 0


def _reconstruct_steps(args):
    import numpy as np

    from . import folders
    from .mapmaking.files import CHECKPOINT, PRODUCT_FILES, write_reconstruction
    from .mapmaking.pipeline import estimate_memory, reconstruct
    from .simulation import load_simulation
    cfg = _config(args)
    source = Path(args.input or cfg.output)
    busy = folders.holder(source, others_only=True)
    if busy is not None:
        raise folders.FolderBusyError(f"{source} is being written by another run "
                                      f"({busy.get('command', '?')}, pid {busy.get('pid')})")
    data = load_simulation(source, bands=cfg.bands.bands)
    data.check_config(cfg)
    nsamp = data.pointing.nsamp
    _check_memory(args, sum(estimate_memory(cfg, nsamp).values()), "the reconstruction")
    out = Path(cfg.output) / "reconstruction" if args.recout is None else Path(args.recout)
    out = folders.output_folder(out, "reconstruction folder (--recout)")
    with folders.claim(out, f"qubic-cl {args.command}"):
        ckpt = out / CHECKPOINT
        present = [p.name for p in map(out.joinpath, PRODUCT_FILES) if p.is_file()]
        if getattr(args, "force", False):
            removed = folders.replace(out, PRODUCT_FILES + (CHECKPOINT,))
            if removed:
                print(f"removed {len(removed)} file(s) of the earlier reconstruction in {out}")
        elif present and not ckpt.exists():
            raise _UserError(f"{out} holds a reconstruction ({present[0]} exists); use "
                             "--force to replace it, or --recout to write elsewhere")
        else:
            folders.replace(out)                       # debris of interrupted writes only
        if ckpt.exists():
            print(f"resuming the PCG from its checkpoint {ckpt}")
        t0 = time.perf_counter()
        rec = reconstruct(cfg, data.pointing, data.tods, data.true_maps, checkpoint=ckpt,
                          progress=not args.quiet, heartbeat=print if args.quiet else None)
        written = write_reconstruction(rec, cfg, out)
        ckpt.unlink(missing_ok=True)
    print(f"reconstruction ({rec.estimator} estimator, convolution {cfg.mapmaking.convolution})"
          f" in {time.perf_counter() - t0:.1f} s: {rec.niter} PCG iterations, "
          f"{'converged' if rec.converged else 'NOT converged'}")
    rms = rec.residual_rms()
    for i, (nu, fw, b) in enumerate(zip(rec.nus, rec.fwhm, rec.bands)):
        line = f"  map {i}: band {b}, nu {nu / 1e9:.3f} GHz, fwhm {np.degrees(fw):.4f} deg"
        if rms is not None:
            line += "; residual RMS on the patch I/Q/U " + "/".join(
                f"{v:.3g}" for v in rms[i]) + " uK"
        print(line)
    _print_written(written)
    return 0


@_user_errors
def _simulate(args):
    return _simulate_steps(args)


@_user_errors
def _reconstruct(args):
    return _reconstruct_steps(args)


@_user_errors
def _run(args):
    rc = _simulate_steps(args, then_reconstruct=True)
    if rc or args.dry_run:
        return rc
    args.input = None
    args.recout = None
    return _reconstruct_steps(args)


@_user_errors
def _spectra(args):
    """BB cross-spectra of the reconstructed maps (D_ℓ) and of their residuals (N_ℓ)."""
    from . import folders
    from .analysis.reconstruction_spectra import PRODUCT_FILES, reconstruction_spectra
    from .mapmaking.files import load_reconstruction
    cfg = _config(args)
    rec = load_reconstruction(Path(args.input) if args.input
                              else Path(cfg.output) / "reconstruction")
    out = Path(cfg.output) / "spectra" if args.recout is None else Path(args.recout)
    out = folders.output_folder(out, "spectra folder (--recout)")
    with folders.claim(out, "qubic-cl spectra"):
        present = [n for n in PRODUCT_FILES if (out / n).is_file()]
        if present and not args.force:
            raise _UserError(f"{out} holds spectra ({', '.join(present)}); use --force to "
                             "replace them (the cached workspaces are kept)")
        folders.replace(out, PRODUCT_FILES)
        t0 = time.perf_counter()
        a = cfg.analysis
        sp = reconstruction_spectra(rec, out, aposize_deg=a.aposize if args.aposize is None
                                    else args.aposize, nlb=a.nlb, lmin=a.lmin, lmax=a.lmax)
    r = sp.result
    print(f"BB cross-spectra of {rec.maps.shape[0]} maps ({len(r['pairs'])} pairs), "
          f"{len(r['ell_eff'])} bins from l_eff = {r['ell_eff'][0]:.1f}, in "
          f"{time.perf_counter() - t0:.1f} s (workspaces: {sp.stats.computed} computed, "
          f"{sp.stats.loaded} loaded)")
    for i, nu in enumerate(r["nus_GHz"]):
        print(f"  map {i} ({nu:.2f} GHz) auto D_l^BB [uK^2]: " + " ".join(
            f"{v:.3g}" for v in r["Dl_BB"][i, i][:6]) + " ...")
    _print_written(sp.files)
    return 0


def _monte_carlo_plan(cfg, nrecs, out, cases=()) -> int:
    """``--dry-run`` of the Monte-Carlo commands: for each nrec, the realisations already
    in ``out`` and those to compute (and a batch's PCG checkpoint), the batch size, the
    memory of one realisation and the cost of a PCG iteration at the rates of H and Hᵀ
    timed now; for the forecast ``cases``, the state of their later stages; nothing is
    written."""
    import copy

    from .analysis.cases import CASES
    from .analysis.forecast import stage_status
    from .analysis.montecarlo import interrupted_batch, recorded_cost
    from .config import ConfigError
    from .folders import holder
    from .mapmaking.pcg import checkpoint_iteration, checkpoint_seconds
    from .mapmaking.pipeline import batch_size, estimate_memory
    from .simulation import estimate
    from .simulation.throughput import measure_rate
    nreal, m = cfg.analysis.nreal, cfg.mapmaking
    busy = holder(out) if out.is_dir() else None
    if busy is not None:
        print(f"note: a run holds {out} now ({busy.get('command', '?')}, process "
              f"{busy.get('pid', '?')}, since {busy.get('since', '?')}): the files below "
              "are its progress so far; it uses cores and memory now, so H and Hᵀ time "
              "slower here and the batch shown may be smaller than the one it solves")
    rate = measure_rate(cfg)
    print(f"H and Hᵀ timed now on {rate['device']}: {rate['H'] / 1e6:.0f} and "
          f"{rate['HT'] / 1e6:.0f} M peak evaluations/s ({rate['seconds']:.1f} s)")
    for nrec in nrecs:
        c = copy.deepcopy(cfg)
        c.bands.nrec = nrec
        try:
            c.validate()
        except ConfigError as e:
            raise _UserError(f"nrec = {nrec}: {e}") from None
        est = estimate(c)
        folder = out / f"noise_nrec{nrec}"
        todo = [k for k in range(nreal) if not (folder / f"noise_{k:04d}.npz").is_file()]
        done = nreal - len(todo)
        k = batch_size(c, est["nsamp"], resume=interrupted_batch(folder, todo))
        need = est["memory_total"] + sum(estimate_memory(c, est["nsamp"]).values())
        it = _pcg_iteration_seconds(c, est, rate)
        plan = (f"{nreal - done} to compute, {min(k, nreal - done)} solved together "
                f"(mapmaking.batch = {m.batch})" if done < nreal else "nothing to compute")
        print(f"nrec {nrec}: {nreal} noise realisations, {done} already in {folder}, "
              f"{plan}; ~{_fmt_bytes(need)} per realisation; a PCG "
              f"iteration ≤ {it:.1f} s per realisation (one at a time at the measured rates; "
              f"a batch shares each kernel pass and costs less), to mc_tol {m.mc_tol:g}, at "
              f"most {m.maxiter} iterations")
        cost = recorded_cost(folder) if todo else None
        if cost is not None:
            print(f"  {cost['file']}, the newest here, records {cost['seconds']:.1f} s per "
                  f"realisation (a batch of {cost['batch']}): about "
                  f"{_fmt_duration(cost['seconds'] * len(todo))} for the {len(todo)} to "
                  "compute at that rate, on the machine and batching it ran with")
        for ckpt in sorted(folder.glob(".pcg_*.npz")) if folder.is_dir() else []:
            at, sec = checkpoint_iteration(ckpt), checkpoint_seconds(ckpt)
            print(f"  {ckpt.name}: PCG checkpoint at iteration {'?' if at is None else at}"
                  + (f" after {_fmt_duration(sec)} of PCG" if sec is not None else "")
                  + " (a run resumes that solve there)")
    for number in cases:
        for line in stage_status(cfg, CASES[number], out):
            print(line)
    print("nothing written (--dry-run)")
    return 0


@_user_errors
def _forecast(args):
    """The four-case chain (``forecast``) or one case (``fit --case N``)."""
    from .analysis.cases import CASES
    from .analysis.forecast import run_forecast
    cfg = _config(args)
    cases = [args.case] if getattr(args, "case", None) is not None else sorted(CASES)
    out = Path(cfg.output) / "forecast"
    print(f"qubic-cl {args.command}: case(s) {', '.join(map(str, cases))}, nside "
          f"{cfg.nside}, {cfg.instrument.ndet} detectors/band x {cfg.pointing.npointings}"
          f" pointings, {cfg.analysis.nreal} noise realisations, covariance "
          f"'{cfg.analysis.covariance}' -> {out}")
    _check_realisation_memory(args, cfg, cfg.analysis.nrec_spectral_imaging)
    if args.dry_run:
        from .analysis.cases import case_config
        from .analysis.forecast import check_covariance
        nrecs = sorted({case_config(cfg, CASES[c]).bands.nrec for c in cases})
        check_covariance(cfg, cases)                 # what the run refuses, refused now
        return _monte_carlo_plan(cfg, nrecs, out, cases)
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
    from .analysis.noise_study import noise_characterisation
    cfg = _config(args)
    out = Path(cfg.output) / "forecast"
    _check_realisation_memory(args, cfg, max(args.nrec))
    if args.dry_run:
        return _monte_carlo_plan(cfg, sorted(set(args.nrec)), out)
    res = noise_characterisation(cfg, args.nrec, out, progress=not args.quiet)
    _print_written([f for r in res.values() for f in r["files"]])
    return 0


_HELP = {
    "config": "TOML configuration (see qubic-cl init); without it the built-in default",
    "set": "override a setting: dotted key = TOML value, repeatable, e.g. --set nside=128 "
           "--set 'mapmaking.estimator=\"none\"'",
    "quiet": "no progress bars",
    "small": "start from the built-in small configuration (the four cases in minutes)",
    "paper": "start from the paper-era production configuration (spec 9.2: repeat "
             "pointing, 4998 samples, nsub 6 per band, fraction 1, coverage cut 0.15, PCG 100 "
             "iterations, 3 years)",
    "memory": "run even when the memory estimate exceeds the memory available",
    "mc_dry_run": "print the Monte-Carlo's plan (realisations done and to do, batch size, "
                  "memory, H and Hᵀ timed on this machine) and stop",
}


def _degrees(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        v = float("nan")
    if not v >= 0:
        raise argparse.ArgumentTypeError(f"must be a number of degrees >= 0 (got {text!r})")
    return v


def _common(p, out_help: str, small: bool = False):
    p.add_argument("config", nargs="?", help=_HELP["config"])
    if small:
        p.add_argument("--small", action="store_true", help=_HELP["small"])
    p.add_argument("--paper", action="store_true", help=_HELP["paper"])
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help=_HELP["set"])
    p.add_argument("--out", help=out_help)
    p.add_argument("--quiet", action="store_true", help=_HELP["quiet"])
    if small:                                   # the Monte-Carlo commands
        p.add_argument("--group-size", type=int, metavar="G",
                       help="under mpirun: MPI ranks per realisation group, each group "
                            "solving its own realisations (mapmaking.group_size; default "
                            "all the ranks in one group)")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="qubic-cl", description="QUBIC spectral-imaging "
                                 "simulations with a matrix-free OpenCL acquisition operator")
    sub = ap.add_subparsers(dest="command", required=True)
    sub.add_parser("devices", help="list OpenCL devices and the one qubic_cl uses")
    i = sub.add_parser("init", help="write the default configuration to a TOML file")
    i.add_argument("path", nargs="?", default="qubic_cl.toml",
                   help="file to write (default qubic_cl.toml)")
    i.add_argument("--force", action="store_true", help="overwrite an existing file")
    i.add_argument("--small", action="store_true",
                   help="write the small forecast configuration instead of the default")
    i.add_argument("--paper", action="store_true",
                   help="write the paper-era production configuration instead")
    for name, helptext in (("simulate", "simulate dual-band TOD (built-in default config "
                                        "without a file)"),
                           ("run", "simulate, then reconstruct")):
        s = sub.add_parser(name, help=helptext)
        _common(s, "output folder (default: the config's 'output')")
        s.add_argument("--force", action="store_true", help="overwrite existing outputs")
        s.add_argument("--dry-run", action="store_true",
                       help="print the memory and time estimate and stop")
        s.add_argument("--ignore-memory", action="store_true", help=_HELP["memory"])
    r = sub.add_parser("reconstruct", help="reconstruct the sub-band maps by PCG")
    _common(r, "simulation folder (default: the config's 'output')")
    r.add_argument("--input", help="folder with tod.h5, pointing.h5 (default --out)")
    r.add_argument("--recout", help="output folder (default <out>/reconstruction)")
    r.add_argument("--force", action="store_true",
                   help="replace an earlier reconstruction in the output folder")
    r.add_argument("--ignore-memory", action="store_true", help=_HELP["memory"])
    sp = sub.add_parser("spectra", help="BB cross-spectra of the reconstructed maps")
    _common(sp, "simulation folder (default: the config's 'output')")
    sp.add_argument("--input", help="reconstruction folder (default <out>/reconstruction)")
    sp.add_argument("--recout", help="output folder (default <out>/spectra)")
    sp.add_argument("--aposize", type=_degrees, default=None,
                    help="C1 apodisation of the patch mask [deg], >= 0 (default: "
                         "analysis.aposize, 10); the bins are analysis.nlb, lmin, lmax")
    sp.add_argument("--force", action="store_true",
                    help="replace earlier spectra in the output folder")
    for name, helptext in (("fit", "sigma(r) of one of the paper's four cases"),
                           ("forecast", "sigma(r) of the paper's four cases and a report")):
        f = sub.add_parser(name, help=helptext)
        _common(f, "output root (default: the config's 'output')", small=True)
        f.add_argument("--ignore-memory", action="store_true", help=_HELP["memory"])
        f.add_argument("--dry-run", action="store_true", help=_HELP["mc_dry_run"])
        if name == "fit":
            f.add_argument("--case", type=int, help="1, 2, 3 or 4 (default: all four)")
    nz = sub.add_parser("noise", help="noise C(theta) and sub-band correlations (Monte-Carlo)")
    _common(nz, "output root (default: the config's 'output')", small=True)
    nz.add_argument("--nrec", type=int, nargs="+", default=[2, 3, 4, 5],
                    help="maps per band to study (default 2 3 4 5)")
    nz.add_argument("--ignore-memory", action="store_true", help=_HELP["memory"])
    nz.add_argument("--dry-run", action="store_true", help=_HELP["mc_dry_run"])
    args = ap.parse_args(argv)
    comm = parallel.world()
    if comm.size == 1:
        return _dispatch(args)
    # under mpirun: logs and progress bars once, by rank 0
    quiet = contextlib.nullcontext()
    if not comm.is_root:
        quiet = contextlib.redirect_stdout(open(os.devnull, "w"))  # noqa: SIM115
        if hasattr(args, "quiet"):
            args.quiet = True
    try:
        with quiet:
            return _dispatch(args)
    except Exception:
        # not a user error (those return 2): the other ranks would wait for this one
        import traceback
        traceback.print_exc()
        comm.comm.Abort(1)
        raise


def _dispatch(args) -> int:
    return {"noise": _noise, "devices": _devices, "init": _init, "simulate": _simulate,
            "reconstruct": _reconstruct, "run": _run, "spectra": _spectra,
            "fit": _forecast, "forecast": _forecast}[args.command](args)


if __name__ == "__main__":
    sys.exit(main())
