"""Planning a Monte-Carlo before it runs: how many realisations are solved together, the
memory of one realisation, the cost of a PCG iteration, and the plan that ``--dry-run``
prints (what the output folder already holds, what is left, at this machine's speed)."""
from __future__ import annotations

import copy
from pathlib import Path

import numpy as np

from ..config import ConfigError
from ..folders import holder
from ..mapmaking.pcg import checkpoint_iteration, checkpoint_seconds
from ..mapmaking.pipeline import estimate_memory
from ..preflight import available_memory, check_memory
from ..simulation import estimate
from ..simulation.throughput import measure_rate
from .cases import CASES, case_config
from .forecast_files import check_output_folder, stage_status

__all__ = ["MAX_AUTO_BATCH", "batch_memory", "batch_size", "check_realisation_memory",
           "format_bytes", "forecast_nrecs", "format_duration", "interrupted_batch",
           "monte_carlo_plan",
           "pcg_iteration_seconds", "recorded_cost"]

#: largest automatic batch (the gain per right-hand side flattens out beyond)
MAX_AUTO_BATCH = 16


def batch_size(cfg, nsamp: int, available: int | None = None, resume: int = 0) -> int:
    """Systems a Monte-Carlo solves together: ``mapmaking.batch``, or with 0 the largest
    k ≤ MAX_AUTO_BATCH whose simulations and reconstructions fit in half the available
    memory (``available`` [bytes], default the system's). ``resume``: the size of an
    interrupted batch whose PCG checkpoint the run could continue; with batch 0 it is kept,
    when ≤ MAX_AUTO_BATCH and it fits in 80 % of the available memory, so that a run
    started while memory was freer neither loses the checkpoint nor regroups the
    realisations."""
    if cfg.mapmaking.batch:
        return cfg.mapmaking.batch
    available = available_memory() if available is None else available
    if available is None:
        return 1
    mem = estimate_memory(cfg, nsamp)
    shared = (mem["preconditioner blocks (host, float64)"]
              + mem["deflation space (host, float64)"])
    per = sum(mem.values()) - shared + estimate(cfg)["memory"]["TOD (host, all bands)"]
    if 1 < resume <= MAX_AUTO_BATCH and shared + resume * per <= 0.8 * available:
        return int(resume)
    return int(max(1, min(MAX_AUTO_BATCH, (available // 2 - shared) // max(per, 1))))


def batch_memory(cfg, nrec: int) -> tuple[int, int]:
    """(k, bytes): the realisations a noise Monte-Carlo with ``nrec`` maps per band solves
    together (at most ``analysis.nreal``) and the memory they hold at once: the shared
    preconditioner blocks and deflation space once, the simulation and reconstruction of
    each realisation k times (the sum :func:`batch_size` fits in the memory)."""
    c = copy.deepcopy(cfg)
    c.bands.nrec = int(nrec)
    est = estimate(c)
    mem = estimate_memory(c, est["nsamp"])
    shared = (mem["preconditioner blocks (host, float64)"]
              + mem["deflation space (host, float64)"])
    per = sum(mem.values()) - shared + est["memory"]["TOD (host, all bands)"]
    k = min(batch_size(c, est["nsamp"]), cfg.analysis.nreal)
    return k, int(shared + k * per)


def format_bytes(n) -> str:
    """'1.50 GiB' or '12.0 MiB'."""
    return f"{n / 2**30:.2f} GiB" if n >= 2**30 else f"{n / 2**20:.1f} MiB"


def format_duration(seconds: float) -> str:
    """'42 s', '25 min' or '3.6 h'."""
    if seconds < 120:
        return f"{seconds:.0f} s"
    return f"{seconds / 60:.0f} min" if seconds < 7200 else f"{seconds / 3600:.1f} h"


def check_realisation_memory(cfg, nrec: int):
    """The memory check of one Monte-Carlo realisation (its simulation and reconstruction
    held together) with ``nrec`` maps per band, before any work: ``preflight.PreflightError``
    when it does not fit in the memory available. An nrec the configuration cannot take is
    left to the run to refuse."""
    c = copy.deepcopy(cfg)
    c.bands.nrec = nrec
    try:
        est = estimate(c)
    except ConfigError:
        return
    need = est["memory_total"] + sum(estimate_memory(c, est["nsamp"]).values())
    check_memory(need, f"one realisation (nrec {nrec})")


def pcg_iteration_seconds(cfg, est: dict, rate: dict | None = None) -> float:
    """Seconds of one PCG iteration of one system (an H and an Hᵀ over the
    reconstruction's sub-frequencies): at the rates ``rate`` measured by
    ``simulation.throughput.measure_rate``, or without them at ``est``'s nominal one
    (``est``: ``simulation.estimate``)."""
    evals = est["evaluations"] * (cfg.mapmaking.nsub_out or cfg.bands.nsub) / cfg.bands.nsub
    if rate is None:
        return 2 * evals / est["rate"]
    return evals / rate["H"] + evals / rate["HT"]


def monte_carlo_plan(cfg, nrecs, out, cases=(), extra=(), log=print) -> None:
    """The plan of a Monte-Carlo command (``--dry-run``), through ``log``: for each nrec,
    the realisations already in ``out`` and those to compute (and a batch's PCG
    checkpoint), the batch size, the memory of one realisation and the cost of a PCG
    iteration at the rates of H and Hᵀ timed now; for the forecast ``cases``, the state of
    their later stages; ``extra``: more lines of state (the scan's). Nothing is written.
    First the run's own folder check (``check_output_folder``, recording nothing):
    ValueError when ``out`` holds a forecast of another configuration; ConfigError for an
    nrec the configuration cannot take."""
    out = Path(out)
    check_output_folder(cfg, out, record=False)          # what the run refuses, refused
    nreal, m = cfg.analysis.nreal, cfg.mapmaking
    busy = holder(out) if out.is_dir() else None
    if busy is not None:
        log(f"note: a run holds {out} now ({busy.get('command', '?')}, process "
            f"{busy.get('pid', '?')}, since {busy.get('since', '?')}): the files below "
            "are its progress so far; it uses cores and memory now, so H and Hᵀ time "
            "slower here and the batch shown may be smaller than the one it solves")
    rate = measure_rate(cfg)
    log(f"H and Hᵀ timed now on {rate['device']}: {rate['H'] / 1e6:.0f} and "
        f"{rate['HT'] / 1e6:.0f} M peak evaluations/s ({rate['seconds']:.1f} s); "
        f"{rate['kernels']}")
    for nrec in nrecs:
        c = copy.deepcopy(cfg)
        c.bands.nrec = nrec
        try:
            c.validate()
        except ConfigError as e:
            raise ConfigError(f"nrec = {nrec}: {e}") from None
        est = estimate(c)
        folder = out / f"noise_nrec{nrec}"
        todo = [k for k in range(nreal) if not (folder / f"noise_{k:04d}.npz").is_file()]
        done = nreal - len(todo)
        k = batch_size(c, est["nsamp"], resume=interrupted_batch(folder, todo))
        need = est["memory_total"] + sum(estimate_memory(c, est["nsamp"]).values())
        it = pcg_iteration_seconds(c, est, rate)
        plan = (f"{nreal - done} to compute, {min(k, nreal - done)} solved together "
                f"(mapmaking.batch = {m.batch})" if done < nreal else "nothing to compute")
        log(f"nrec {nrec}: {nreal} noise realisations, {done} already in {folder}, "
            f"{plan}; ~{format_bytes(need)} per realisation; a PCG "
            f"iteration ≤ {it:.1f} s per realisation (one at a time at the measured rates; "
            f"a batch shares each kernel pass and costs less), to mc_tol {m.mc_tol:g}, at "
            f"most {m.maxiter} iterations")
        cost = recorded_cost(folder) if todo else None
        if cost is not None:
            log(f"  {cost['file']}, the newest here, records {cost['seconds']:.1f} s per "
                f"realisation (a batch of {cost['batch']}): about "
                f"{format_duration(cost['seconds'] * len(todo))} for the {len(todo)} to "
                "compute at that rate, on the machine and batching it ran with")
        for ckpt in sorted(folder.glob(".pcg_*.npz")) if folder.is_dir() else []:
            at, sec = checkpoint_iteration(ckpt), checkpoint_seconds(ckpt)
            log(f"  {ckpt.name}: PCG checkpoint at iteration {'?' if at is None else at}"
                + (f" after {format_duration(sec)} of PCG" if sec is not None else "")
                + " (a run resumes that solve there)")
    for number in cases:
        for line in stage_status(cfg, CASES[number], out):
            log(line)
    for line in extra:
        log(line)
    log("nothing written (--dry-run)")


def forecast_nrecs(cfg, cases) -> list:
    """The nrec values (maps per band) of the forecast ``cases``, sorted."""
    return sorted({case_config(cfg, CASES[c]).bands.nrec for c in cases})


def interrupted_batch(out, todo) -> int:
    """Size of the batch whose PCG checkpoint ``.pcg_batch_<first>_<last>.npz`` starts at
    the first realisation to do (the batch a killed run was solving), else 0."""
    if not todo:
        return 0
    first = todo[0]
    for f in sorted(Path(out).glob(f".pcg_batch_{first:04d}_*.npz")):
        try:
            last = int(f.stem.rsplit("_", 1)[1])
        except ValueError:
            continue
        if last > first and all(k in todo for k in range(first, last + 1)):
            return last - first + 1
    return 0



def recorded_cost(folder) -> dict | None:
    """The cost the newest realisation file of ``folder`` that records one gives
    (``seconds`` per realisation amortised over its ``batch``, and its ``file``), or None
    (no file, or none written by a version that records it)."""
    files = sorted(Path(folder).glob("noise_[0-9]*.npz"), key=lambda p: p.stat().st_mtime,
                   reverse=True) if Path(folder).is_dir() else []
    for p in files:
        try:
            with np.load(p) as f:
                if "seconds" in f.files and "batch" in f.files:
                    return {"seconds": float(f["seconds"]), "batch": int(f["batch"]),
                            "file": p.name}
        except (OSError, ValueError):       # damaged: the run itself says so
            continue
    return None
