"""The files of a forecast folder: the set-up it was made with (``forecast_config.json``,
:func:`check_output_folder`), where each stage writes, the cache keys of the spectra and
the fingerprints of the maps they were computed from, and what the folder holds of a case
(for ``--dry-run``)."""
from __future__ import annotations

import copy
import hashlib
import json
from pathlib import Path

import numpy as np

from .. import parallel
from ..config import RENAMED, SimulationConfig
from ..io import load_npz, read_json, save_text
from ..mapmaking.pcg import checkpoint_iteration
from ..provenance import SOLVER_KEYS, ProvenanceError, config_diff
from .cases import case_config

__all__ = ["RECOMPUTE", "SOLVER_KEYS", "binning_key", "check_output_folder", "current_rows",
           "first_realisations", "map_fingerprints", "same_binning", "sky_path", "sky_record",
           "sky_warnings", "stage_status", "stored_realisations", "stored_spectra"]


RECOMPUTE = "delete it and run the same command again to recompute it"


def sky_path(cfg, case, out) -> Path:
    """The file of the case's noiseless sky reconstruction (shared by the cases with the
    same sky and nrec)."""
    nrec = case_config(cfg, case).bands.nrec
    return Path(out) / f"sky_{'cmb_dust' if case.dust else 'cmb'}_nrec{nrec}.npz"


def stage_status(cfg, case, out) -> list[str]:
    """What a forecast run in ``out`` still has to do for ``case`` after its noise
    Monte-Carlo, read from the files (for ``--dry-run``): the sky reconstruction (done,
    resumable from a PCG checkpoint, or to do) and the spectra (done for this binning,
    partly done, or to do; the noise maps are not read, so spectra whose maps changed
    since, which the run recomputes, count as done)."""
    sky = sky_path(cfg, case, out)
    ckpt = sky.parent / f".pcg_{sky.stem}.npz"
    if sky.is_file():
        lines = [f"sky reconstruction {sky.name}: done"]
    elif ckpt.is_file():
        it = checkpoint_iteration(ckpt)
        lines = [f"sky reconstruction {sky.name}: to finish, PCG checkpoint at iteration "
                 f"{'?' if it is None else it} ({ckpt.name})"]
    else:
        lines = [f"sky reconstruction {sky.name}: to do"]
    channels = list(cfg.analysis.planck_channels) if case.planck else []
    key = binning_key(cfg, case, channels)
    folder = Path(out) / f"case{case.number}"
    nreal = cfg.analysis.nreal

    stored = (stored_realisations(folder / "spectra.npz", key)
              | stored_realisations(folder / ".spectra_partial.npz", key))
    ndone = len([k for k in stored if k < nreal])
    if ndone == nreal:
        lines.append(f"spectra of {nreal} realisations: done")
    elif ndone:
        lines.append(f"spectra: {ndone} of {nreal} realisations done, {nreal - ndone} to "
                     "compute")
    else:
        lines.append(f"spectra of {nreal} realisations: to compute")
    return [f"case {case.number}: {x}" for x in lines]


_NREAL_SLOT = 4                     # where n_real sits in a spectra cache key


def binning_key(cfg, case, channels) -> str:
    """The cache key of a case's spectra (JSON): the binning, the maps and n_real."""
    a = cfg.analysis
    key = [a.aposize, a.nlb, a.lmin, a.lmax, a.nreal,
           list(channels) if case.planck else [], a.planck_beam]
    if a.mask_cut:                  # appended only when set: earlier caches stay valid
        key.append(a.mask_cut)
    if case.spectral_imaging and a.nrec_spectral_imaging != 2:      # the same
        key.append(["nrec", a.nrec_spectral_imaging])
    return json.dumps(key)


def same_binning(stored, key) -> bool:
    """Whether the spectra cache key ``stored`` is ``key`` up to n_real. The spectra of
    realisation k depend on the binning, the map list and noise map k, not on how many
    realisations the run had, so such a file's realisations are reused."""
    try:
        a, b = json.loads(str(stored)), json.loads(key)
        del a[_NREAL_SLOT], b[_NREAL_SLOT]
    except (ValueError, TypeError, IndexError):
        return False
    return a == b


def stored_spectra(stored, key) -> dict:
    """{k: (signal, noise, fingerprint, seconds)} of the realisations in ``stored`` (a
    loaded ``spectra.npz``, rows 0, 1, ..., or ``.spectra_partial.npz``, rows ``k``) if
    its key is ``key`` up to n_real, else {}: upper-triangle spectra, the fingerprint of
    the maps they were computed from (``map_fingerprints``) and the wall seconds they
    took (0 and NaN in files of earlier versions, which did not store them)."""
    if stored is None or not same_binning(stored.get("key"), key):
        return {}
    ks = stored["k"] if "k" in stored else range(len(stored["noise"]))
    fps = stored["fingerprint"] if "fingerprint" in stored else np.zeros(len(ks), np.uint64)
    sec = stored["seconds"] if "seconds" in stored else np.full(len(ks), np.nan)
    return {int(k): (s, n, np.uint64(f), float(t))
            for k, s, n, f, t in zip(ks, stored["signal"], stored["noise"], fps, sec)}


def map_fingerprints(noise, sky, nreal: int) -> np.ndarray:
    """(nreal,) uint64: for realisation k, the first 8 bytes of the SHA-1 of what its
    spectra are computed from: the sky maps, noise map k and the seed of its Planck
    noise. Noise maps recomputed differently (another batching: differences at
    ``mc_tol``) or another sky reconstruction change it, and the stored spectra of those
    realisations are then recomputed, not reused."""
    base = hashlib.sha1(np.ascontiguousarray(sky["maps"]))
    out = np.empty(nreal, np.uint64)
    for k in range(nreal):
        h = base.copy()
        h.update(np.ascontiguousarray(noise["maps"][k]))
        h.update(np.int64(noise["seed_planck"][k]).tobytes())
        out[k] = np.frombuffer(h.digest()[:8], np.uint64)[0]
    return out


def current_rows(rows: dict, fingerprints) -> tuple[dict, set]:
    """``rows`` (``stored_spectra``) split into those still valid for this run's maps
    and the set of realisations k < n_real whose stored fingerprint is not that of
    their map now (0, not stored, counts as the same)."""
    stale = {k for k, (_, _, f, _) in rows.items()
             if k < len(fingerprints) and f and f != fingerprints[k]}
    return {k: v for k, v in rows.items() if k not in stale}, stale


def first_realisations(sp: dict, nreal: int, key: str) -> dict:
    """The spectra ``sp`` of a run with more realisations, cut to the first ``nreal``."""
    cut = {n: sp[n][:nreal] for n in ("signal", "noise", "fingerprint", "seconds")
           if n in sp}
    return dict(sp, key=key, **cut)


def stored_realisations(path, key) -> set:
    """The realisations whose spectra the file ``path`` holds for the binning of ``key``
    (empty: no file, another binning, or unreadable); read for ``--dry-run``."""
    try:
        return set(stored_spectra(load_npz(path), key))
    except (OSError, ValueError):          # absent, or damaged (InputFileError)
        return set()


def sky_record(sky, path) -> dict:
    """How far a sky reconstruction's PCG went (``fit.json`` key ``sky_reconstruction``):
    file, niter, converged, final ‖r‖/‖b‖, tol and the wall seconds it took, with its
    earlier runs (None in files written before they were stored)."""
    def get(k, cast):
        return cast(sky[k][()]) if k in sky and np.isfinite(sky[k]).all() else None
    return {"file": Path(path).name, "niter": get("niter", int),
            "converged": None if "converged" not in sky else bool(sky["converged"]),
            "residual": get("residual", float), "tol": get("tol", float),
            "seconds": get("seconds", float)}


def sky_warnings(record: dict) -> list[str]:
    """A warning when the sky reconstruction behind a case's data stopped before its
    tolerance (its maps are off by about the residual, the data vector with them)."""
    if record.get("converged") is not False:
        return []
    res, tol = record.get("residual"), record.get("tol")
    return [f"the sky reconstruction {record['file']} stopped at {record['niter']} PCG "
            f"iterations (mapmaking.maxiter) before its tolerance"
            + (f": ‖r‖/‖b‖ = {res:.2e} against tol {tol:.0e}" if res is not None and
               tol is not None else "")]


def _fingerprint(cfg) -> dict:
    d = cfg.to_dict() if not isinstance(cfg, dict) else copy.deepcopy(cfg)
    d.pop("analysis", None)
    d.pop("output", None)
    d.pop("cmm", None)                  # component map-making is not part of a forecast
    for key in SOLVER_KEYS:
        d.get("mapmaking", {}).pop(key, None)
    return json.loads(json.dumps(d))


def _with_defaults(record: dict, defaults: dict) -> dict:
    """``record`` with every key of ``defaults`` it lacks (recursively) set to its default:
    a configuration key added by a later version defaults to the behaviour of the versions
    before it, so a record written before the key existed used that default."""
    out = dict(record)
    for k, v in defaults.items():
        if k not in out:
            out[k] = copy.deepcopy(v)
        elif isinstance(v, dict) and isinstance(out[k], dict):
            out[k] = _with_defaults(out[k], v)
    return out


def check_output_folder(cfg, out, record: bool = True):
    """Make sure the folder ``out`` holds (parts of) a Monte-Carlo and forecast of this
    simulation set-up (every key but ``analysis``, ``output`` and :data:`SOLVER_KEYS`), or
    nothing: ProvenanceError naming the differing keys when it holds another one. A key missing
    from the record (written by a version that did not have it) counts as its default
    value. ``record``: the set-up is written to ``forecast_config.json`` on first use (a
    run); without it nothing is written (``--dry-run``, ``planning.monte_carlo_plan``)."""
    out = Path(out)
    f = out / "forecast_config.json"
    mine = _fingerprint(cfg)
    if parallel.is_file(f):
        theirs = read_json(f)
        for (section, old), new in RENAMED.items():     # records of earlier versions
            if old in theirs.get(section, {}):
                theirs[section][new] = theirs[section].pop(old)
        theirs = _with_defaults(_fingerprint(theirs), _fingerprint(SimulationConfig()))
        if theirs != mine:
            diff = config_diff(theirs, mine)
            raise ProvenanceError(f"{out} holds a forecast of another configuration (differs "
                                  f"in {', '.join(diff[:6])}); use another output folder")
    elif record:
        out.mkdir(parents=True, exist_ok=True)
        save_text(f, json.dumps(mine, indent=1))
