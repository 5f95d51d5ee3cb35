"""Where a product came from, and what it is.

Every product (a simulation, a reconstruction, spectra, a noise realisation) has an
identity: :func:`identity`, a hash of the configuration tables that define it and of the
identities of its inputs. Each of its files carries the same record
(:func:`product_record`: kind, id, inputs, the defining configuration) — an HDF5 file as
the attribute ``product``, a FITS map as the header card ``QCL_PROD``, an npz archive as
the entry ``product``, a JSON file as the key ``product``; ``config.toml`` names the
product in its first comment line (:func:`toml_comment`); figures, which nothing reads
back, carry none. A reader
(:func:`check_same_product`) refuses files of one folder that belong to different
products, and a product built from another input than the one it is given
(:func:`check_input`), naming both files and the differing keys, before any work.
Files written before identities existed carry no record and are not checked.

Besides, products record :func:`record` (the qubic_cl version and the full configuration
as TOML): ``tod.h5`` (per band), ``pointing.h5``, the forecast's ``fit.json``, the scan's
rows. A consumer compares the settings it depends on with :func:`check` and refuses a
mismatch, naming both values, before any work starts.
"""
from __future__ import annotations

import copy
import hashlib
import json
import math
import tomllib
from pathlib import Path

from ._version import __version__
from .errors import InputFileError, UserError

__all__ = ["ProvenanceError", "record", "recorded_config", "check", "KINDS", "SOLVER_KEYS",
           "identity", "product_record", "read_product", "check_same_product", "check_input",
           "toml_comment", "config_diff"]


class ProvenanceError(UserError, ValueError):
    """Data made with settings other than the ones a command is given."""


def record(cfg) -> dict:
    """{"qubic_cl_version": ..., "config": the full configuration as TOML text}."""
    return {"qubic_cl_version": __version__, "config": cfg.to_toml()}


def recorded_config(rec) -> dict | None:
    """The configuration dict of a record (or of attributes holding one), None if absent
    or unreadable (products of older versions)."""
    text = rec.get("config") if hasattr(rec, "get") else None
    if isinstance(text, bytes):
        text = text.decode()
    if not isinstance(text, str):
        return None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError:
        return None


def _same(a, b) -> bool:
    if isinstance(a, float) or isinstance(b, float):
        try:
            return math.isclose(float(a), float(b), rel_tol=1e-12, abs_tol=0.0)
        except (TypeError, ValueError):
            return False
    if hasattr(a, "tolist"):
        a = a.tolist()
    if hasattr(b, "tolist"):
        b = b.tolist()
    return a == b


def _show(v):
    if hasattr(v, "tolist"):
        v = v.tolist()
    if isinstance(v, list) and len(v) > 6:
        return f"[{', '.join(map(repr, v[:3]))}, ... ({len(v)} values)]"
    return repr(v)


def check(expected: dict, found: dict, source: str, hints: dict | None = None) -> None:
    """ProvenanceError listing every key whose ``found`` value (read from ``source``)
    differs from the ``expected`` one (the command's configuration); keys absent from
    ``found`` (older products) are not checked. ``hints``: {key: advice} added to the
    message when that key differs."""
    keys = [k for k in expected if k in found and not _same(expected[k], found[k])]
    if not keys:
        return
    bad = [f"{k} = {_show(expected[k])} here, {_show(found[k])} in {source}" for k in keys]
    advice = sorted({(hints or {}).get(k, "") for k in keys} - {""})
    raise ProvenanceError("the configuration does not match the data it is given: "
                          + "; ".join(bad) + "".join(f". {h}" for h in advice))


# --- product identities -------------------------------------------------------------

#: mapmaking keys that change the cost of a solve, not its maps (beyond the PCG
#: tolerance): a product or a Monte-Carlo folder may be continued with other values
SOLVER_KEYS = ("batch", "batch_solver", "checkpoint_every", "deflation", "group_size")
#: the configuration that defines each kind of product (top-level keys and tables); the
#: rest (output folder, solver settings, analysis) changes how it is made or used
KINDS = {
    "simulation": ("nside", "precision", "instrument", "bands", "pointing", "sky", "noise"),
    "reconstruction": ("nside", "precision", "instrument", "bands", "pointing", "sky",
                       "noise", "mapmaking"),
    "noise-realisation": ("nside", "precision", "instrument", "bands", "pointing", "sky",
                          "noise", "mapmaking"),
    "spectra": (),
    # component map-making: besides these, the mapmaking keys it uses (the reconstruction's
    # sub-bands, the patch) are its ``extra`` settings
    "cmm": ("nside", "precision", "instrument", "bands", "pointing", "sky", "noise", "cmm"),
}
#: the FITS header card of the record
FITS_CARD = "QCL_PROD"


def _defining(kind: str, cfg) -> dict:
    if kind not in KINDS:
        raise ValueError(f"kind: must be one of {sorted(KINDS)} (got {kind!r})")
    d = cfg if isinstance(cfg, dict) else cfg.to_dict()
    out = {k: copy.deepcopy(d[k]) for k in KINDS[kind] if k in d}
    for key in SOLVER_KEYS:
        out.get("mapmaking", {}).pop(key, None)
    return json.loads(json.dumps(out))          # plain JSON types (lists, not tuples)


def identity(kind: str, cfg, inputs: dict | None = None, extra: dict | None = None) -> str:
    """The 16-hex-digit identity of a product of ``kind`` (a key of :data:`KINDS`) made
    from ``cfg`` (a SimulationConfig or its dict), the identities of its ``inputs``
    ({kind: id or None}) and ``extra`` settings of its own (e.g. the binning of spectra)."""
    text = json.dumps({"kind": kind, "config": _defining(kind, cfg), "inputs": inputs or {},
                       "extra": extra or {}}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def product_record(kind: str, cfg, inputs: dict | None = None,
                   extra: dict | None = None) -> dict:
    """The record every file of a product carries: {"kind", "id", "inputs", "config" (the
    defining configuration), "extra", "qubic_cl_version"}."""
    return {"kind": kind, "id": identity(kind, cfg, inputs, extra), "inputs": inputs or {},
            "config": _defining(kind, cfg), "extra": extra or {},
            "qubic_cl_version": __version__}


def read_product(path) -> dict | None:
    """The product record of the file ``path`` (.h5, .fits, .npz, .json), None when
    it carries none (written before identities, or not a qubic_cl file) or cannot be
    opened (damaged: the reader of its content says how); :class:`InputFileError` naming
    the file when the record itself is unreadable."""
    path = Path(path)
    try:
        text = _record_text(path)
    except Exception:           # a damaged file: its own reader names what is wrong
        return None
    if text is None:
        return None
    try:
        rec = json.loads(text)
    except ValueError as exc:
        raise InputFileError(f"{path}: its product record is not readable ({exc})") from None
    if not (isinstance(rec, dict) and isinstance(rec.get("id"), str)
            and isinstance(rec.get("kind"), str)):
        raise InputFileError(f"{path}: its product record is not one of qubic_cl")
    return rec


def _record_text(path: Path) -> str | None:
    suffix = path.suffix.lower()
    if suffix == ".h5":
        import h5py
        with h5py.File(path, "r") as f:
            v = f.attrs.get("product")
        return v.decode() if isinstance(v, bytes) else v
    if suffix == ".fits":
        import warnings

        from astropy.io import fits
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")         # a truncated file: its reader tells
            with fits.open(path) as hdus:
                for h in hdus:
                    if FITS_CARD in h.header:
                        return str(h.header[FITS_CARD])
        return None
    if suffix == ".npz":
        import numpy as np
        with np.load(path, allow_pickle=False) as f:
            return str(f["product"][()]) if "product" in f.files else None
    if suffix == ".json":
        d = json.loads(path.read_text(encoding="utf-8"))
        return json.dumps(d["product"]) if isinstance(d, dict) and "product" in d else None
    raise ValueError(f"no product record in a {suffix} file")


def toml_comment(product: dict) -> str:
    """The first line of a product's ``config.toml``: its kind and identity (a comment,
    for the reader of the file: no command reads it back)."""
    return (f"# product: {product['kind']} {product['id']} (qubic_cl "
            f"{product['qubic_cl_version']})\n")


def config_diff(a, b, prefix="") -> list:
    """The dotted keys, sorted, whose values differ between the nested dicts ``a`` and
    ``b`` (a key present in one only counts)."""
    if isinstance(a, dict) and isinstance(b, dict):
        return [k for key in sorted(set(a) | set(b))
                for k in config_diff(a.get(key), b.get(key), f"{prefix}{key}.")]
    return [] if a == b else [prefix.rstrip(".") or "the configuration"]


def _differ(a: dict, b: dict) -> str:
    keys = config_diff(a.get("config", {}), b.get("config", {}))
    keys += [f"its {k} input" for k in sorted(set(a.get("inputs", {})) | set(b.get("inputs", {})))
             if a.get("inputs", {}).get(k) != b.get("inputs", {}).get(k)]
    keys += [f"{k}" for k in sorted(set(a.get("extra", {})) | set(b.get("extra", {})))
             if a.get("extra", {}).get(k) != b.get("extra", {}).get(k)]
    if a.get("kind") != b.get("kind"):
        keys.insert(0, f"kind ({a.get('kind')} / {b.get('kind')})")
    return ", ".join(keys[:6]) + (f" and {len(keys) - 6} more" if len(keys) > 6 else "") \
        if keys else "their records"


def check_same_product(paths, kind: str) -> dict | None:
    """The record shared by the files ``paths`` of one product of ``kind``; InputFileError,
    naming two files and the keys that differ, when they belong to different products (or
    one is of another kind). Files without a record are skipped; None when none has one."""
    first = first_path = None
    for p in paths:
        rec = read_product(p)
        if rec is None:
            continue
        if rec["kind"] != kind:
            raise InputFileError(f"{p}: a file of a {rec['kind']}, not of a {kind}")
        if first is None:
            first, first_path = rec, p
        elif rec["id"] != first["id"]:
            raise InputFileError(
                f"{p} and {first_path} belong to different {kind}s ({rec['id']} and "
                f"{first['id']}, differing in {_differ(rec, first)}): the folder mixes the "
                f"files of two runs; make the {kind} again")
    return first


def check_input(product: dict | None, where, kind: str, given: dict | None, source) -> None:
    """InputFileError when ``product`` (the record of the product in ``where``) was built
    from another ``kind`` input than ``given`` (the record of the one in ``source``),
    naming both. Nothing is checked when either has no record."""
    if product is None or given is None:
        return
    made_from = product.get("inputs", {}).get(kind)
    if made_from is not None and made_from != given["id"]:
        raise InputFileError(
            f"{where} was made from another {kind} ({made_from}) than the one in {source} "
            f"({given['id']}, made with other settings: compare the two folders' "
            f"config.toml); make it again from this {kind}, or give its own {kind}")
