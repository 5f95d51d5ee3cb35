"""Writing results atomically: a file the user asked for is either complete or absent.

Formats: maps are HEALPix FITS (healpy ``write_map``, RING, galactic); TOD and pointings
are HDF5 (``qubic_cl.pointing_io`` for pointings, :func:`save_tod` / :func:`load_tod`
for TOD). Every writer writes a temporary file in the destination folder, then renames
it (``os.replace``).

TOD file layout (``tod.h5``), one group per band named ``"150"`` / ``"220"``:

* ``tod`` (ndet, nsamp) float32/float64 [W], signal + noise;
* ``sigma`` (ndet,) [W], white noise per sample (the σ of N⁻¹);
* ``detector_index`` (ndet,) packed index of each row in the 992-detector focal plane;
* ``nu``, ``dnu`` (nsub,) [Hz] integration sub-frequencies and widths; ``nu_rec`` (nrec,);
* attributes ``band`` [GHz], ``nsub``, ``nrec``, ``rule``, ``kmax``, ``fraction``,
  ``nside``, ``period`` [s], ``units`` = 'W'.
"""
from __future__ import annotations

import os
import uuid
from pathlib import Path

import numpy as np

__all__ = ["atomic_write", "check_writable", "load_tod", "map_columns", "save_map", "save_npz",
           "save_text", "save_tod"]


def check_writable(paths, overwrite: bool = False):
    """Fail before any computation if an output exists (unless ``overwrite``) or its
    folder cannot be created/written."""
    for p in map(Path, paths):
        if p.exists() and not overwrite:
            raise FileExistsError(f"{p} exists (use --force to overwrite)")
        p.parent.mkdir(parents=True, exist_ok=True)
        if not os.access(p.parent, os.W_OK):
            raise PermissionError(f"cannot write to {p.parent}")


def atomic_write(path, write) -> Path:
    """Write the file ``path`` atomically: afterwards it is either complete or as before.

    Calls ``write(tmp)`` with ``tmp`` (str) a unique temporary name ending in ".part" in
    the folder of ``path`` (created if missing); ``write`` creates that file (so it gets
    the user's umask permissions) and must name the format explicitly where a library
    infers it from the suffix. Then renames ``tmp`` to ``path`` (``os.replace``, which
    replaces an existing file). If ``write`` raises, the temporary file is removed and
    the exception propagates. Returns ``path`` as a :class:`~pathlib.Path`.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # a unique name, created by the writer itself (so with the user's umask permissions)
    tmp = str(path.parent / f".{path.name}.{uuid.uuid4().hex}.part")
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def save_npz(path, **arrays) -> Path:
    def write(tmp):
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)
    return atomic_write(path, write)


def save_text(path, text: str) -> Path:
    """A UTF-8 text file (JSON, Markdown), written atomically."""
    def write(tmp):
        with open(tmp, "w", encoding="utf-8") as f:
            f.write(text)
    return atomic_write(path, write)


def map_columns(nus) -> list:
    """FITS column names ``I_<ν>GHz``, ``Q_…``, ``U_…`` of maps at ``nus`` [Hz]."""
    return [f"{s}_{nu / 1e9:.4f}GHz" for nu in nus for s in "IQU"]


def save_map(path, maps, dtype=np.float32, **kw) -> Path:
    """HEALPix FITS (RING, galactic) of ``maps`` (npix,) or (ncol, npix), float32 by default."""
    import healpy as hp
    maps = np.asarray(maps, dtype)

    def write(tmp):
        hp.write_map(tmp, maps, overwrite=True, dtype=maps.dtype, coord="G", **kw)
    return atomic_write(path, write)


def save_tod(path, bands: dict) -> Path:
    """Write ``{band: dict(tod=..., sigma=..., detector_index=..., nu=..., dnu=...,
    nu_rec=..., attrs=dict(...))}`` to one HDF5 file (layout in the module docstring)."""
    import h5py

    def write(tmp):
        with h5py.File(tmp, "w") as f:
            f.attrs["format"] = "qubic_cl tod"
            f.attrs["format_version"] = 1
            for band, d in bands.items():
                g = f.create_group(str(band))
                for k, v in d.items():
                    if k == "attrs":
                        g.attrs.update(v)
                    else:
                        g.create_dataset(k, data=v)
                g.attrs["units"] = "W"
    return atomic_write(path, write)


def load_tod(path) -> dict:
    """Read a TOD file written by :func:`save_tod`: ``{band: dict(datasets..., attrs)}``."""
    import h5py
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"TOD file not found: {path}")
    out = {}
    with h5py.File(path, "r") as f:
        for name, g in f.items():
            d = {k: g[k][()] for k in g}
            d["attrs"] = dict(g.attrs)
            out[int(name)] = d
    return out
