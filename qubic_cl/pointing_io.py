"""Pointing files in HDF5: :func:`save_pointing`, :func:`load_pointing`.

Layout (format_version 1), one file per pointing, root group ``/``:

========================  ==============================  =====================================
item                      type, shape                     content
========================  ==============================  =====================================
``azimuth``               dataset float64 (nsamp,)        azimuth [deg], from North toward East
``elevation``             dataset float64 (nsamp,)        elevation [deg]
``pitch``                 dataset float64 (nsamp,)        instrument pitch [deg]
``angle_hwp``             dataset float64 (nsamp,)        half-wave-plate angle [deg]
``time``                  dataset float64 (nsamp,)        time since date_obs [s]
``rotations`` (optional)  dataset float64 (nsamp, 3, 3)   galactic → instrument matrices, only
                                                          for a Pointing built from rotations
attr ``date_obs``         str                             UTC start 'YYYY-MM-DD HH:MM:SS'
attr ``latitude``         float64                         site latitude [deg]
attr ``longitude``        float64                         site longitude [deg], east-positive
attr ``period``           float64                         sampling period [s]
attr ``fix_az``           bool                            rotations horizontal, no sky rotation
attr ``format_version``   int                             1
attr ``format``           str                             'qubic_cl pointing'
========================  ==============================  =====================================

Each dataset carries a ``units`` attribute ('deg', 's' or '1'). Everything is stored at
full float64 precision, so a loaded Pointing gives bit-identical galactic→instrument
rotations. Writes are atomic (a temporary file in the destination folder, then
``os.replace``): a failed write leaves any previous file untouched and no partial file.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .io import InputFileError, atomic_write
from .pointing import Pointing

__all__ = ["FORMAT_VERSION", "load_pointing", "save_pointing"]

FORMAT_VERSION = 1
_FORMAT = "qubic_cl pointing"
_DATASETS = {"azimuth": "deg", "elevation": "deg", "pitch": "deg", "angle_hwp": "deg",
             "time": "s"}
_ATTRS = ("date_obs", "latitude", "longitude", "period", "fix_az", "format_version")


def save_pointing(path, pointing: Pointing, attrs: dict | None = None) -> Path:
    """Write ``pointing`` to the HDF5 file ``path`` (layout in the module docstring),
    atomically; returns the path. The destination folder must exist. ``attrs``: extra
    file attributes (e.g. the provenance record)."""
    import h5py

    if not isinstance(pointing, Pointing):
        # a ValueError, like every input error of qubic_cl: the CLI reports those to the user
        msg = f"pointing: must be a qubic_cl Pointing (got {type(pointing)})"
        raise ValueError(msg)  # noqa: TRY004
    path = Path(path)
    if not path.parent.is_dir():
        raise FileNotFoundError(f"{path}: folder {path.parent} does not exist")

    def write(tmp):
        with h5py.File(tmp, "w") as f:
            f.attrs["format"] = _FORMAT
            f.attrs["format_version"] = FORMAT_VERSION
            f.attrs["date_obs"] = str(pointing.date_obs)
            f.attrs["latitude"] = float(pointing.latitude)
            f.attrs["longitude"] = float(pointing.longitude)
            f.attrs["period"] = float(pointing.period)
            f.attrs["fix_az"] = bool(pointing.fix_az)
            f.attrs.update(attrs or {})
            for name, unit in _DATASETS.items():
                f.create_dataset(name, data=np.asarray(getattr(pointing, name), np.float64))
                f[name].attrs["units"] = unit
            if pointing.rotations is not None:
                f.create_dataset("rotations", data=np.asarray(pointing.rotations, np.float64))
                f["rotations"].attrs["units"] = "1"
    return atomic_write(path, write)


def _attr(f, path, name):
    if name not in f.attrs:
        raise InputFileError(f"{path}: not a qubic_cl pointing file, missing attribute "
                             f"'{name}'")
    v = f.attrs[name]
    return v.decode() if isinstance(v, bytes) else v


def load_pointing(path) -> Pointing:
    """Read a :class:`Pointing` written by :func:`save_pointing`.

    Raises FileNotFoundError if ``path`` does not exist, :class:`~qubic_cl.io.InputFileError`
    (a ValueError) naming the file and the item if it is not readable HDF5, not a qubic_cl
    pointing file, lacks a dataset/attribute, has a newer format_version, or holds
    inconsistent arrays.
    """
    import h5py

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: pointing file not found")
    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        raise InputFileError(f"{path}: not a readable HDF5 pointing file ({exc})") from exc
    try:
        with f:
            attrs, data = _read(f, path)
    except OSError as exc:          # a readable header, damaged data
        raise InputFileError(f"{path}: damaged pointing file, its data cannot be read "
                             f"({exc})") from exc
    try:
        return Pointing(data["azimuth"], data["elevation"], data["pitch"], data["angle_hwp"],
                        time=data["time"], date_obs=str(attrs["date_obs"]),
                        latitude=float(attrs["latitude"]), longitude=float(attrs["longitude"]),
                        period=float(attrs["period"]), fix_az=bool(attrs["fix_az"]),
                        rotations=data.get("rotations"))
    except (ValueError, TypeError) as exc:
        raise InputFileError(f"{path}: invalid pointing data: {exc}") from exc


def _read(f, path: Path):
    import h5py

    fmt = _attr(f, path, "format")
    if fmt != _FORMAT:
        raise InputFileError(f"{path}: not a qubic_cl pointing file (its format is {fmt!r}, "
                             f"expected {_FORMAT!r})")
    attrs = {name: _attr(f, path, name) for name in _ATTRS}
    try:
        version = int(attrs["format_version"])
    except (TypeError, ValueError) as exc:
        raise InputFileError(f"{path}: attribute 'format_version' is not an integer "
                             f"({attrs['format_version']!r})") from exc
    if version > FORMAT_VERSION:
        raise InputFileError(f"{path}: format_version {version} is newer than this reader "
                             f"(<= {FORMAT_VERSION}); update qubic_cl")
    data = {}
    for name in (*_DATASETS, "rotations"):
        if name not in f:
            if name == "rotations":
                continue
            raise InputFileError(f"{path}: missing dataset '{name}'")
        if not isinstance(f[name], h5py.Dataset):
            # a malformed file (its content, not the argument's type)
            raise InputFileError(f"{path}: '{name}' is not a dataset")  # noqa: TRY004
        data[name] = f[name][()]
    return attrs, data
