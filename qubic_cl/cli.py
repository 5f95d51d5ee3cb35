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
import sys
import time
import tomllib
from pathlib import Path

__all__ = ["main"]


def _devices(args):
    from .device import NoOpenCLError, get_device, list_devices
    try:
        devs = list_devices()
        chosen = get_device().device
    except NoOpenCLError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    for ip, idv, p, d in devs:
        mark = "*" if d == chosen else " "
        print(f"{mark} [{ip}:{idv}] {p.name.strip()}: {d.name.strip()} "
              f"({d.max_compute_units} CU, {d.global_mem_size / 2**30:.1f} GiB, "
              f"fp64 {'yes' if 'cl_khr_fp64' in d.extensions else 'no'})")
    print("* = the device qubic_cl uses (set PYOPENCL_CTX='<platform>:<device>' or "
          "QUBIC_CL_DEVICE='<name substring>' to choose another)")
    return 0


def _load_config(args):
    from .config import ConfigError, SimulationConfig
    d = {}
    if getattr(args, "small", False):
        if args.config:
            raise ConfigError("give a config file or --small, not both")
        from .analysis.forecast import small_config
        d = small_config().to_dict()
    if args.config:
        path = Path(args.config)
        if not path.is_file():
            raise ConfigError(f"config: file not found: {path}")
        with open(path, "rb") as f:
            try:
                d = tomllib.load(f)
            except tomllib.TOMLDecodeError as exc:
                raise ConfigError(f"config: {path} is not valid TOML ({exc})") from exc
    for item in args.set or []:
        key, sep, value = item.partition("=")
        if not sep:
            raise ConfigError(f"--set {item!r}: expected key=value")
        try:
            v = tomllib.loads(f"v = {value}")["v"]
        except tomllib.TOMLDecodeError:
            v = value                      # bare string
        *parents, leaf = key.strip().split(".")
        node = d
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = v
    cfg = SimulationConfig.from_dict(d)
    if args.out:
        cfg.output = args.out
    return cfg.validate()


def _init(args):
    from .config import SimulationConfig
    from .io import save_text
    path = Path(args.path)
    if path.exists() and not args.force:
        print(f"error: {path} exists (use --force to overwrite)", file=sys.stderr)
        return 2
    if args.small:
        from .analysis.forecast import small_config
        cfg, what = small_config(), "the small forecast configuration"
    else:
        cfg, what = SimulationConfig(), "the default configuration"
    save_text(path, cfg.to_toml())
    print(f"wrote {what} to {path}")
    return 0


def _fmt_bytes(n):
    return f"{n / 2**30:.2f} GiB" if n >= 2**30 else f"{n / 2**20:.1f} MiB"


def _print_written(paths, sizes: bool = False):
    print("wrote:")
    for p in paths:
        print(f"  {p}  ({_fmt_bytes(Path(p).stat().st_size)})" if sizes else f"  {p}")


def _simulate(args):
    from . import io
    from .config import ConfigError
    from .simulation import estimate, output_files, run_simulation, write_simulation
    try:
        cfg = _load_config(args)
        est = estimate(cfg)
        files = output_files(cfg, cfg.output)
        if not args.dry_run:
            io.check_writable(files, overwrite=args.force)
    except (ConfigError, ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    b = cfg.bands
    print(f"qubic-cl simulate: bands {b.bands} GHz, nside {cfg.nside}, {cfg.pointing.strategy} "
          f"pointing ({est['nsamp']} samples), nsub {b.nsub}/band ({b.rule}), nrec {b.nrec}/band, "
          f"{cfg.instrument.ndet} detectors/band, {cfg.precision}")
    print(f"estimate on {est['device']}: {est['evaluations']:.3g} peak evaluations, "
          f"~{est['seconds']:.0f} s, memory ~{_fmt_bytes(est['memory_total'])}")
    for k, v in est["memory"].items():
        print(f"    {k:<38} {_fmt_bytes(v)}")
    if args.dry_run:
        return 0
    t0 = time.perf_counter()
    sim = run_simulation(cfg, progress=not args.quiet)
    written = write_simulation(sim, cfg.output)
    print(f"done in {time.perf_counter() - t0:.1f} s; timings: " +
          ", ".join(f"{k} {v:.1f} s" for k, v in sim.timings.items()))
    s = sim.summary()["patch"]
    print(f"patch: centre (l, b) = ({s['center_galactic'][0]:.2f}, {s['center_galactic'][1]:.2f}) deg, "
          f"radius {s['radius']:.1f} deg at coverage > 0.2, fsky {s['fsky']:.4f}")
    _print_written(written, sizes=True)
    return 0


def _read_inputs(cfg, folder):
    """pointing, {band: (tod, sigma)}, {band: true maps} or None from a simulate folder."""
    import healpy as hp
    import numpy as np

    from .io import load_tod
    from .pointing_io import load_pointing
    folder = Path(folder)
    for name in ("tod.h5", "pointing.h5"):
        if not (folder / name).is_file():
            raise FileNotFoundError(f"{folder / name} not found (run qubic-cl simulate first, "
                                    "or give --input DIR with tod.h5 and pointing.h5)")
    pointing = load_pointing(folder / "pointing.h5")
    data = load_tod(folder / "tod.h5")
    tods = {b: (d["tod"], d["sigma"]) for b, d in data.items() if b in cfg.bands.bands}
    true = {}
    for b in cfg.bands.bands:
        f = folder / f"true_maps_{b}.fits"
        if not f.is_file():
            return pointing, tods, None
        m = np.array(hp.read_map(f, field=None, dtype=np.float64))
        true[b] = m.reshape(-1, 3, m.shape[-1])
    return pointing, tods, true


def _reconstruct_and_write(cfg, pointing, tods, true, out, args):
    import numpy as np

    from .mapmaking.output import write_reconstruction
    from .mapmaking.pipeline import reconstruct
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    ckpt = out / "pcg_state.npz"
    if ckpt.exists():
        print(f"resuming the PCG from its checkpoint {ckpt}")
    t0 = time.perf_counter()
    rec = reconstruct(cfg, pointing, tods, true, checkpoint=ckpt, progress=not args.quiet)
    written = write_reconstruction(rec, cfg, out)
    ckpt.unlink(missing_ok=True)
    print(f"reconstruction ({rec.estimator} estimator, convolution {cfg.mapmaking.convolution})"
          f" in {time.perf_counter() - t0:.1f} s: {rec.niter} PCG iterations, "
          f"{'converged' if rec.converged else 'NOT converged'}")
    for i, (nu, fw, b) in enumerate(zip(rec.nus, rec.fwhm, rec.bands)):
        line = f"  map {i}: band {b}, nu {nu / 1e9:.3f} GHz, fwhm {np.degrees(fw):.4f} deg"
        if rec.residuals is not None:
            r = rec.residuals[i][:, rec.seenpix]
            line += "; residual RMS on the patch I/Q/U " + "/".join(
                f"{v:.3g}" for v in np.sqrt((r ** 2).mean(axis=1))) + " uK"
        print(line)
    _print_written(written)
    return 0


def _reconstruct(args):
    from .config import ConfigError
    try:
        cfg = _load_config(args)
        pointing, tods, true = _read_inputs(cfg, args.input or cfg.output)
    except (ConfigError, ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    out = Path(cfg.output) / "reconstruction" if args.recout is None else Path(args.recout)
    try:
        return _reconstruct_and_write(cfg, pointing, tods, true, out, args)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


def _run(args):
    rc = _simulate(args)
    if rc or args.dry_run:
        return rc
    args.input = None
    args.recout = None
    return _reconstruct(args)


def _spectra(args):
    """BB cross-spectra of the reconstructed maps (D_ℓ) and of their residuals (N_ℓ)."""
    import healpy as hp
    import json

    import numpy as np

    from .config import ConfigError
    try:
        cfg = _load_config(args)
        rec = Path(args.input) if args.input else Path(cfg.output) / "reconstruction"
        for name in ("maps.fits", "seenpix.fits", "metadata.json"):
            if not (rec / name).is_file():
                raise FileNotFoundError(f"{rec / name} not found (run qubic-cl reconstruct first)")
        meta = json.loads((rec / "metadata.json").read_text())
        seen = hp.read_map(rec / "seenpix.fits") > 0.5
        if not seen.any():
            raise ValueError(f"{rec / 'seenpix.fits'}: the mask has no pixels")
    except (ConfigError, ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    from . import io, plots
    from .analysis.spectra import Binning, CrossSpectra, make_mask, spectrum_pairs

    def read(name):
        m = np.array(hp.read_map(rec / name, field=None, dtype=np.float64))
        return m.reshape(-1, 3, m.shape[-1])

    maps = read("maps.fits")
    out = Path(cfg.output) / "spectra" if args.recout is None else Path(args.recout)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    mask = make_mask(seen, aposize_deg=args.aposize)
    cs = CrossSpectra(mask, Binning(hp.npix2nside(seen.size)), meta["fwhm_deg"],
                      cache_dir=out / "workspaces")
    result = dict(ell_eff=cs.binning.ell_eff, nus_GHz=np.array(meta["nus_GHz"]),
                  pairs=np.array(spectrum_pairs(maps.shape[0])), Dl_BB=cs.compute(maps))
    if (rec / "residuals.fits").is_file():
        result["Nl_BB"] = cs.compute(read("residuals.fits"))
    written = [io.save_npz(out / "spectra.npz", **result)]
    nus = result["nus_GHz"]
    print(f"BB cross-spectra of {maps.shape[0]} maps ({len(result['pairs'])} pairs), "
          f"{len(result['ell_eff'])} bins from l_eff = {result['ell_eff'][0]:.1f}, in "
          f"{time.perf_counter() - t0:.1f} s (workspaces: {cs.stats.computed} computed, "
          f"{cs.stats.loaded} loaded)")
    for i, nu in enumerate(nus):
        line = f"  map {i} ({nu:.2f} GHz) auto D_l^BB [uK^2]: " + " ".join(
            f"{v:.3g}" for v in result["Dl_BB"][i, i][:6]) + " ..."
        print(line)
    shown = {{"Dl_BB": "maps", "Nl_BB": "residuals"}[k]: result[k]
             for k in ("Dl_BB", "Nl_BB") if k in result}
    written.append(plots.plot_bb_spectra(out / "spectra_bb.png", result["ell_eff"], shown,
                                         [f"{nu:.1f} GHz" for nu in nus]))
    _print_written(written)
    return 0


def _forecast(args):
    """The four-case chain (``forecast``) or one case (``fit --case N``)."""
    from .analysis.forecast import CASES, run_forecast
    from .config import ConfigError
    try:
        cfg = _load_config(args)
        cases = [args.case] if getattr(args, "case", None) is not None else sorted(CASES)
        out = Path(cfg.output) / "forecast"
        print(f"qubic-cl {args.command}: case(s) {', '.join(map(str, cases))}, nside "
              f"{cfg.nside}, {cfg.instrument.ndet} detectors/band x {cfg.pointing.npointings}"
              f" pointings, {cfg.analysis.nreal} noise realisations, covariance "
              f"'{cfg.analysis.covariance}' -> {out}")
        results = run_forecast(cfg, cases, out, progress=not args.quiet)
    except (ConfigError, ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print("sigma(r):")
    for c, f in results.items():
        print(f"  case {c} ({f['title']}): {f['sigma_r']:.4f} MCMC, {f['sigma_r_fisher']:.4f}"
              f" Fisher, <r> = {f['posterior']['r']['mean']:+.4f} (paper {f['paper_sigma_r']})")
    print(f"wrote {out / 'report.md'}")
    return 0


def _noise(args):
    from .analysis.noise_study import noise_characterisation
    from .config import ConfigError
    try:
        cfg = _load_config(args)
        out = Path(cfg.output) / "forecast"
        res = noise_characterisation(cfg, args.nrec, out, progress=not args.quiet)
    except (ConfigError, ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    _print_written([f for r in res.values() for f in r["files"]])
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="qubic-cl", description="QUBIC spectral-imaging "
                                 "simulations with a matrix-free OpenCL acquisition operator")
    sub = ap.add_subparsers(dest="command", required=True)
    sub.add_parser("devices", help="list OpenCL devices and the one qubic_cl uses")
    i = sub.add_parser("init", help="write the default configuration to a TOML file")
    i.add_argument("path", nargs="?", default="qubic_cl.toml")
    i.add_argument("--force", action="store_true")
    i.add_argument("--small", action="store_true",
                   help="write the small forecast configuration instead of the default")
    s = sub.add_parser("simulate", help="simulate dual-band TOD (built-in default config "
                       "without a file)")
    s.add_argument("config", nargs="?", help="TOML configuration (see qubic-cl init)")
    s.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override a setting, e.g. --set nside=128 --set bands.nsub=4")
    s.add_argument("--out", help="output folder (default: the config's 'output')")
    s.add_argument("--force", action="store_true", help="overwrite existing outputs")
    s.add_argument("--dry-run", action="store_true",
                   help="print the memory and time estimate and stop")
    s.add_argument("--quiet", action="store_true", help="no progress bars")
    for name, helptext in (("reconstruct", "reconstruct the sub-band maps by PCG"),
                           ("run", "simulate, then reconstruct")):
        r = sub.add_parser(name, help=helptext)
        r.add_argument("config", nargs="?", help="TOML configuration (see qubic-cl init)")
        r.add_argument("--set", action="append", metavar="KEY=VALUE")
        r.add_argument("--out", help="simulation folder (default: the config's 'output')")
        r.add_argument("--quiet", action="store_true", help="no progress bars")
        if name == "reconstruct":
            r.add_argument("--input", help="folder with tod.h5, pointing.h5 (default --out)")
            r.add_argument("--recout", help="output folder (default <out>/reconstruction)")
        else:
            r.add_argument("--force", action="store_true")
            r.add_argument("--dry-run", action="store_true")
    sp = sub.add_parser("spectra", help="BB cross-spectra of the reconstructed maps")
    sp.add_argument("config", nargs="?")
    sp.add_argument("--set", action="append", metavar="KEY=VALUE")
    sp.add_argument("--out", help="simulation folder (default: the config's 'output')")
    sp.add_argument("--input", help="reconstruction folder (default <out>/reconstruction)")
    sp.add_argument("--recout", help="output folder (default <out>/spectra)")
    sp.add_argument("--aposize", type=float, default=10.0, help="C1 apodisation [deg]")
    for name, helptext in (("fit", "sigma(r) of one of the paper's four cases"),
                           ("forecast", "sigma(r) of the paper's four cases and a report")):
        f = sub.add_parser(name, help=helptext)
        f.add_argument("config", nargs="?", help="TOML configuration (see qubic-cl init)")
        f.add_argument("--small", action="store_true",
                       help="the built-in small configuration (the four cases in minutes)")
        f.add_argument("--set", action="append", metavar="KEY=VALUE")
        f.add_argument("--out", help="output root (default: the config's 'output')")
        f.add_argument("--quiet", action="store_true", help="no progress bars")
        if name == "fit":
            f.add_argument("--case", type=int, help="1, 2, 3 or 4 (default: all four)")
    nz = sub.add_parser("noise", help="noise C(theta) and sub-band correlations (Monte-Carlo)")
    nz.add_argument("config", nargs="?", help="TOML configuration (see qubic-cl init)")
    nz.add_argument("--small", action="store_true", help="the built-in small configuration")
    nz.add_argument("--nrec", type=int, nargs="+", default=[2, 3, 4, 5],
                    help="maps per band to study (default 2 3 4 5)")
    nz.add_argument("--set", action="append", metavar="KEY=VALUE")
    nz.add_argument("--out", help="output root (default: the config's 'output')")
    nz.add_argument("--quiet", action="store_true", help="no progress bars")
    args = ap.parse_args(argv)
    return {"noise": _noise, "devices": _devices, "init": _init, "simulate": _simulate,
            "reconstruct": _reconstruct, "run": _run, "spectra": _spectra,
            "fit": _forecast, "forecast": _forecast}[args.command](args)


if __name__ == "__main__":
    sys.exit(main())
