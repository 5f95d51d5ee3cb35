"""The files of a simulation folder: what :func:`write_simulation` writes and
:func:`load_simulation` reads back.

| file | content |
|---|---|
| ``config.toml`` | the full configuration used |
| ``pointing.h5`` | the pointing (layout in ``qubic_cl.pointing_io``) |
| ``tod.h5`` | one group per band: TOD [W], σ per sample [W], sub-frequencies (``qubic_cl.io``) |
| ``submaps_<band>.fits`` | input sky at each sub-frequency [µK_CMB] |
| ``true_maps_<band>.fits`` | true reconstructed-band maps [µK_CMB] |
| ``coverage_<band>.fits`` | coverage / max |
| ``summary.json`` | timings, peak evaluations, pointing and patch summary |

Every file is written atomically.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import io
from ..device import get_device
from ..pointing import Pointing
from ..pointing_io import load_pointing, save_pointing
from .run import Simulation

__all__ = ["SimulationData", "output_files", "write_simulation", "load_simulation"]


def output_files(cfg, out) -> list:
    """The files :func:`write_simulation` writes into the folder ``out``."""
    out = Path(out)
    files = [out / "config.toml", out / "pointing.h5", out / "tod.h5", out / "summary.json"]
    for b in cfg.bands.bands:
        files += [out / f"submaps_{b}.fits", out / f"true_maps_{b}.fits",
                  out / f"coverage_{b}.fits"]
    return files


def write_simulation(sim: Simulation, out) -> list:
    """Write every product of ``sim`` into ``out`` (atomically, file by file); returns
    the paths written."""
    from .. import __version__
    out = Path(out)
    cfg = sim.config
    written = [io.save_text(out / "config.toml", cfg.to_toml()),
               save_pointing(out / "pointing.h5", sim.pointing)]
    tod = {}
    for b, r in sim.bands.items():
        sb, inst = r.subbands, r.instrument
        tod[b] = dict(tod=r.tod, sigma=r.sigma, detector_index=inst.detectors.index,
                      nu=sb.nu, dnu=sb.dnu, nu_rec=sb.nu_rec,
                      attrs=dict(band=b, nsub=sb.nsub, nrec=sb.nrec, rule=sb.rule,
                                 kmax=inst.kmax, fraction=inst.fraction, nside=cfg.nside,
                                 period=sim.pointing.period))
    written.append(io.save_tod(out / "tod.h5", tod))
    for b, r in sim.bands.items():
        sb = r.subbands
        written.append(io.save_map(out / f"submaps_{b}.fits",
                                   r.submaps.reshape(-1, r.submaps.shape[-1]),
                                   column_names=io.map_columns(sb.nu), column_units="uK_CMB"))
        written.append(io.save_map(out / f"true_maps_{b}.fits",
                                   r.true_maps.reshape(-1, r.true_maps.shape[-1]),
                                   column_names=io.map_columns(sb.nu_rec), column_units="uK_CMB"))
        written.append(io.save_map(out / f"coverage_{b}.fits", r.coverage))
    summary = dict(version=__version__, device=get_device().name, timings=sim.timings,
                   nsamp=sim.pointing.nsamp,
                   evaluations={str(b): r.nevaluations for b, r in sim.bands.items()},
                   **{k: _jsonable(v) for k, v in sim.summary().items()})
    written.append(io.save_text(out / "summary.json", json.dumps(summary, indent=2)))
    return written


@dataclass
class SimulationData:
    """What a simulation folder holds for the map-maker.

    pointing : Pointing; tods : {band: (tod (ndet, nsamp) [W], sigma (ndet,) [W])};
    true_maps : {band: (nrec, 3, npix) [µK_CMB]}, or None when a band has none (data
    from elsewhere); attrs : {band: the TOD file's attributes (nsub, nrec, rule, kmax,
    fraction, nside, period)}.
    """

    pointing: Pointing
    tods: dict
    true_maps: dict | None
    attrs: dict


def load_simulation(folder, bands=None) -> SimulationData:
    """Read ``tod.h5``, ``pointing.h5`` and, when every band has one,
    ``true_maps_<band>.fits`` from a folder written by :func:`write_simulation` (or any
    folder holding the first two). ``bands``: the bands [GHz] to read (default all)."""
    import healpy as hp
    folder = Path(folder)
    for name in ("tod.h5", "pointing.h5"):
        if not (folder / name).is_file():
            raise FileNotFoundError(f"{folder / name} not found (run qubic-cl simulate first, "
                                    "or give --input DIR with tod.h5 and pointing.h5)")
    pointing = load_pointing(folder / "pointing.h5")
    data = io.load_tod(folder / "tod.h5")
    if bands is None:
        bands = sorted(data)
    tods = {b: (d["tod"], d["sigma"]) for b, d in data.items() if b in bands}
    attrs = {b: d["attrs"] for b, d in data.items() if b in bands}
    true = {}
    for b in bands:
        f = folder / f"true_maps_{b}.fits"
        if not f.is_file():
            true = None
            break
        m = np.array(hp.read_map(f, field=None, dtype=np.float64))
        true[b] = m.reshape(-1, 3, m.shape[-1])
    return SimulationData(pointing, tods, true, attrs)


def _jsonable(v):
    if isinstance(v, dict):
        return {k: _jsonable(x) for k, x in v.items()}
    if isinstance(v, (tuple, list, np.ndarray)):
        return [_jsonable(x) for x in v]
    if isinstance(v, np.generic):
        return v.item()
    return v
