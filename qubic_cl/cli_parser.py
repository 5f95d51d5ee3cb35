"""The arguments of every ``qubic-cl`` verb, their help, and the configuration they give
(the commands are in :mod:`qubic_cl.cli`)."""
from __future__ import annotations

import argparse

from .config import BOUNDS, SimulationConfig
from .errors import UserError
from .workflows.cases import paper_config, small_config

__all__ = ["UsageError", "build_parser", "config_from_args"]


class UsageError(UserError):
    """A command given arguments it cannot take together: stops with a message and exit
    status 2."""

_HELP = {
    "config": "TOML configuration (see qubic-cl init); without it the built-in default",
    "set": "override a setting: dotted key = TOML value, repeatable, e.g. --set nside=128 "
           "--set 'mapmaking.estimator=\"none\"'",
    "quiet": "no progress bars",
    "small": "start from the built-in small configuration (the four cases in minutes)",
    "paper": "start from the paper-era production configuration (repeat pointing, 4998 "
             "samples, nsub 6 per band, fraction 1, coverage cut 0.15, PCG stopped at 100 "
             "iterations, 3 years)",
    "memory": "run even when the memory estimate exceeds the memory available",
    "mc_dry_run": "print the Monte-Carlo's plan (realisations done and to do, batch size, "
                  "memory, H and Hᵀ timed on this machine) and stop",
}


def _aposize(text: str) -> float:
    """--aposize: the range of analysis.aposize."""
    bounds = BOUNDS["analysis.aposize"]
    try:
        v = float(text)
    except ValueError:
        v = float("nan")
    if v != v or v not in bounds:
        raise argparse.ArgumentTypeError(f"must be a number in {bounds} (got {text!r})")
    return v


def _common(p, out_help: str, small: bool = False):
    p.add_argument("config", nargs="?", help=_HELP["config"])
    if small:
        p.add_argument("--small", action="store_true", help=_HELP["small"])
    p.add_argument("--paper", action="store_true", help=_HELP["paper"])
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help=_HELP["set"])
    p.add_argument("--out", metavar="DIR", help=out_help)
    p.add_argument("--quiet", action="store_true", help=_HELP["quiet"])
    if small:                                   # the Monte-Carlo commands
        p.add_argument("--group-size", type=int, metavar="G",
                       help="under mpirun: MPI ranks per realisation group, each group "
                            "solving its own realisations (mapmaking.group_size; default "
                            "all the ranks in one group)")


def build_parser() -> argparse.ArgumentParser:
    """The parser of ``qubic-cl``: one sub-command per verb."""
    ap = argparse.ArgumentParser(prog="qubic-cl", description="QUBIC spectral-imaging "
                                 "simulations with a matrix-free OpenCL acquisition operator")
    ap.add_argument("--debug", action="store_true", help="print the traceback of a "
                    "user's error too (a defect always prints its traceback)")
    sub = ap.add_subparsers(dest="command", required=True)
    sub.add_parser("devices", help="list the OpenCL devices; '*' marks the one qubic_cl "
                   "uses (PYOPENCL_CTX, QUBIC_CL_DEVICE or the first GPU)")
    i = sub.add_parser("init", help="write the default configuration, every key, to a "
                       "TOML file to edit")
    i.add_argument("path", nargs="?", default="qubic_cl.toml",
                   help="file to write (default qubic_cl.toml)")
    i.add_argument("--force", action="store_true", help="overwrite an existing file")
    i.add_argument("--small", action="store_true",
                   help="write the small forecast configuration instead of the default")
    i.add_argument("--paper", action="store_true",
                   help="write the paper-era production configuration instead")
    for name, helptext in (("simulate", "simulate the pointing, input maps and TOD of "
                                        "both focal planes"),
                           ("run", "simulate, then reconstruct the sub-band maps")):
        s = sub.add_parser(name, help=helptext)
        _common(s, "output folder (default: the config's 'output')")
        s.add_argument("--force", action="store_true",
                       help="replace an earlier simulation in the output folder, and the "
                            "reconstruction and spectra made from it")
        s.add_argument("--dry-run", action="store_true",
                       help="print the memory and time estimate (H and Hᵀ timed for a "
                            "few seconds) and stop; nothing is written")
        s.add_argument("--ignore-memory", action="store_true", help=_HELP["memory"])
    r = sub.add_parser("reconstruct", help="reconstruct the sub-band maps of a simulation "
                       "by PCG (an interrupted one resumes from its checkpoint)")
    _common(r, "simulation folder (default: the config's 'output')")
    r.add_argument("--input", metavar="DIR",
                   help="folder with tod.h5 and pointing.h5 (default: --out)")
    r.add_argument("--recout", metavar="DIR",
                   help="output folder (default <out>/reconstruction)")
    r.add_argument("--force", action="store_true",
                   help="replace an earlier reconstruction in the output folder")
    r.add_argument("--ignore-memory", action="store_true", help=_HELP["memory"])
    cm = sub.add_parser("cmm", help="component map-making: the CMB and dust maps and the "
                        "dust spectral index fitted from the TOD of a simulation (an "
                        "interrupted fit resumes after its outer steps done)")
    _common(cm, "simulation folder (default: the config's 'output')")
    cm.add_argument("--input", metavar="DIR",
                    help="folder with tod.h5 and pointing.h5 (default: --out)")
    cm.add_argument("--cmmout", metavar="DIR", help="output folder (default <out>/cmm)")
    cm.add_argument("--force", action="store_true",
                    help="replace an earlier component map-making in the output folder")
    cm.add_argument("--dry-run", action="store_true",
                    help="run every check of the run and print its plan; nothing is "
                         "written")
    sp = sub.add_parser("spectra", help="BB cross-spectra (NaMaster) of the reconstructed "
                        "maps and of their residuals")
    _common(sp, "simulation folder (default: the config's 'output')")
    sp.add_argument("--input", metavar="DIR",
                    help="reconstruction folder (default <out>/reconstruction)")
    sp.add_argument("--recout", metavar="DIR", help="output folder (default <out>/spectra)")
    sp.add_argument("--aposize", type=_aposize, default=None, metavar="DEG",
                    help="C1 apodisation of the patch mask [deg], in [0, 90] (default: "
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
            f.add_argument("--case", type=int, metavar="N",
                           help="the case: 1 CMB only, 2 CMB + dust (QUBIC), 3 as 2 + Planck "
                                "HFI, 4 spectral imaging + Planck HFI (default: all four)")
    nz = sub.add_parser("noise", help="noise Monte-Carlo: C(theta), Stokes x sub-band "
                        "correlations and the noise budget for each nrec")
    _common(nz, "output root (default: the config's 'output')", small=True)
    nz.add_argument("--nrec", type=int, nargs="+", default=[2, 3, 4, 5],
                    help="maps per band to study (default 2 3 4 5)")
    nz.add_argument("--ignore-memory", action="store_true", help=_HELP["memory"])
    nz.add_argument("--dry-run", action="store_true", help=_HELP["mc_dry_run"])
    sc = sub.add_parser("scan", help="bias on r and sigma(r) against the dust sky and nrec "
                        "(spectral imaging against a classical imager)")
    _common(sc, "output root (default: the config's 'output'; the scan is in <out>/scan)",
            small=True)
    sc.add_argument("--skies", nargs="+", default=["mbb", "varying-beta", "decorrelated"],
                    metavar="SKY", help="dust skies (sky.dust_model values) to scan: mbb, "
                    "varying-beta, decorrelated (default all three)")
    sc.add_argument("--nrec", type=int, nargs="+", default=[1, 2, 4],
                    help="maps per band to scan, each dividing bands.nsub (default 1 2 4)")
    sc.add_argument("--ignore-memory", action="store_true", help=_HELP["memory"])
    sc.add_argument("--dry-run", action="store_true",
                    help="print the scan's plan (Monte-Carlo, sky reconstructions, spectra, "
                         "fits done and to do; memory; H and Hᵀ timed now) and stop")
    return ap


def config_from_args(args):
    """The validated configuration of a command: its file (or ``--small``, or the
    built-in default), the ``--set`` overrides and ``--out``."""
    base = None
    small, paper = getattr(args, "small", False), getattr(args, "paper", False)
    if small or paper:
        if args.config or (small and paper):
            raise UsageError("give one of: a config file, --small, --paper")
        base = (small_config() if small else paper_config()).to_dict()
    sets = list(args.set or ())
    if getattr(args, "group_size", None) is not None:
        sets.append(f"mapmaking.group_size={args.group_size}")
    return SimulationConfig.load(args.config, sets, base=base,
                                 output=getattr(args, "out", None))
