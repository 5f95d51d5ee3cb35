"""Tables of the documentation built from the result files of ``benchmarks/results/`` and
``validation/results/``: each function returns Markdown, and ``TABLES`` names them for
the ``<!-- generated: NAME -->`` markers of the pages (``mkdocs_hooks.py``)."""
from __future__ import annotations

import json
import math
from pathlib import Path

import config_reference

ROOT = Path(__file__).resolve().parents[2]
BENCH = ROOT / "benchmarks" / "results"
VALID = ROOT / "validation" / "results"

__all__ = ["TABLES", "render"]


def _load(path: Path):
    return json.loads(path.read_text())


def _table(header, rows) -> list[str]:
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return out


def _tol(t: float) -> str:
    return f"{t:.0e}".replace("e-0", "e-")


# --- the noise Monte-Carlo (benchmarks/montecarlo.py) ------------------------------------

def _is_baseline(row) -> bool:
    return row["k"] == 1 and row["preconditioner"] in ("block", "stokes")   # 3x3 blocks


def _label(row) -> str:
    if _is_baseline(row):
        return f"baseline: one solve to {_tol(row['tol'])}, 3×3 blocks"
    if row["k"] == 1:
        return f"one solve, {row['preconditioner']}, {_tol(row['tol'])}"
    solver = "block PCG" if row["solver"] == "block" else f"{row['solver']} PCGs"
    return f"{row['k']} together, {solver}, {row['preconditioner']}, {_tol(row['tol'])}"


def _steady(row) -> bool:
    for a, b in (("probe_mps", "probe_after_mps"), ("h_probe_mps", "h_probe_after_mps")):
        if a in row and b in row and abs(row[b] / row[a] - 1) > 0.25:
            return False
    return True


def montecarlo() -> str:
    """One table per (file, nrec) of the catalog, each with its machine and command."""
    out = []
    for entry in _load(BENCH / "index.json")["montecarlo"]:
        data = _load(BENCH / entry["file"])
        rows = [r for r in data["rows"] if r["nrec"] == entry["nrec"]]
        base = next((r for r in rows if _is_baseline(r)), None)
        if base is None:
            raise ValueError(f"{entry['file']}: no baseline row for nrec {entry['nrec']}")
        rows.sort(key=lambda r: (not _is_baseline(r), -r["tol"], r["k"]))
        machine = next((r["machine"] for r in rows if "machine" in r), None)
        machine = entry.get("machine", machine)
        cfg = data["config"]
        probes = any("probe_mps" in r for r in rows)
        header = ["row", "s / realisation", "sim / set-up / PCG", "iterations", "speed-up",
                  "peak RSS"] + (["probes CSR / H [M/s], start → end"] if probes else [])
        best = min(r["total"] for r in rows)      # the rows' times are per realisation
        body = []
        for r in rows:
            per = r["total"]
            cells = [_label(r) + ("" if _steady(r) else " (speed changed during the row)"),
                     f"**{per:.1f}**" if per == best else f"{per:.1f}",
                     f"{r['sim']:.1f} / {r['setup']:.1f} / {r['pcg']:.1f}",
                     r["iterations"], f"{base['total'] / per:.1f}", f"{r['rss_gib']:.1f} GiB"]
            if probes:
                cells.append(f"{r['probe_mps']:.0f} / {r['h_probe_mps']:.0f} → "
                             f"{r['probe_after_mps']:.0f} / {r['h_probe_after_mps']:.0f}"
                             if "probe_mps" in r else "")
            body.append(cells)
        out += [f"**nrec {entry['nrec']}, {machine}** (nside {cfg['nside']}, {cfg['ndet']} "
                f"detectors × {cfg['npointings']} pointings per band, {cfg['precision']}; "
                f"`benchmarks/results/{entry['file']}`)", ""]
        out += _table(header, body)
        out += ["", f"```\n{entry['command']}\n```", ""]
        if entry.get("note"):
            out += [entry["note"], ""]
    return "\n".join(out)


# --- the operator, MPI and the forecast's stages -----------------------------------------

def operator() -> str:
    d = _load(BENCH / "operator.json")
    c = d["config"]
    body = [[r["pointing"], r["precision"], r["nsub"], r["fraction"], r["H"], r["HT"]]
            for r in d["rows"]]
    out = [f"**{d['machine']}**: {c['ndet']} detectors × {c['nsamp']} samples, nside "
           f"{c['nside']}, kmax {c['kmax']}, {c['band_GHz']} GHz; {d['unit']} "
           "(`benchmarks/results/operator.json`)", ""]
    out += _table(["pointing", "precision", "nsub", "fraction", "H [M/s]", "Hᵀ [M/s]"], body)
    return "\n".join(out + ["", f"```\n{d['command']}\n```"])


def operator_widths() -> str:
    """The vector-width table of ``operator.py --widths``: the rows of the largest nsamp
    (all rows are in the file)."""
    d = _load(BENCH / "operator_widths.json")
    nsamp = max(r["nsamp"] for r in d["rows"])
    body = [[r["target"], r["width"], r["precision"], r["nsub"], r["H"], r["HT"],
             f"{r['H_csr']:.2f}", f"{r['HT_csr']:.2f}"]
            for r in d["rows"] if r["nsamp"] == nsamp]
    c = d["config"]
    more = len({r["nsamp"] for r in d["rows"]}) > 1
    out = [f"**{d['machine']}** ({d['device']}): {c['ndet']} detectors × {nsamp} samples, "
           f"nside {c['nside']}, kmax {c['kmax']}, {c['band_GHz']} GHz, {c['pointing']} "
           f"pointing, fraction {c['fraction']}; {d['unit']}, the best of {c['rounds']} "
           f"rounds; CSR: the stored scipy matrix in the same run, H {d['csr']['H']} and "
           f"Hᵀ {d['csr']['HT']} M/s (`benchmarks/results/operator_widths.json`"
           + (", which also holds the rows of fewer samples)" if more else ")"), ""]
    out += _table(["compiled for", "width", "precision", "nsub", "H [M/s]", "Hᵀ [M/s]",
                   "H / CSR", "Hᵀ / CSR"], body)
    if d.get("note"):
        out += ["", d["note"]]
    return "\n".join(out + ["", f"```\n{d['command']}\n```"])


def mpi() -> str:
    d = _load(BENCH / "mpi.json")
    it = [[f"{r['ranks']} ({r['device']})", f"{r['simulation_s']} s", f"{r['setup_s']} s",
           r["s_per_iteration"], r["speedup"], f"{r['sent_per_rank_MB']} MB",
           f"{r['in_sums_percent']} %", f"{r['rss_per_rank_GB']:.2f} GB"]
          for r in d["iteration_rows"]]
    mc = [[r["layout"], r["s_per_realisation"], r["speedup"]] for r in d["mc_rows"]]
    out = [f"**{d['machine']}**; PCG iteration: {d['config']['iteration']} "
           "(`benchmarks/results/mpi.json`)", ""]
    out += _table(["ranks", "simulation", "set-up", "s / PCG iteration", "speed-up",
                   "sent per rank per iteration", "in the sums", "peak RSS per rank"], it)
    out += ["", f"Monte-Carlo: {d['config']['mc']}", ""]
    out += _table(["Monte-Carlo", "s / realisation", "speed-up"], mc)
    return "\n".join(out + ["", f"```\n{d['command']}\n```"])


def forecast_stages() -> str:
    d = _load(BENCH / "forecast_full_stages.json")
    body = [[r["stage"], f"{r['seconds']:,} s".replace(",", " ")
             + (f" ({r['note']})" if r.get("note") else "")] for r in d["rows"]]
    out = [f"**{d['machine']}** (`benchmarks/results/forecast_full_stages.json`)", ""]
    return "\n".join(out + _table(["stage", "wall time"], body))


# --- validation ---------------------------------------------------------------------------

def block_cg() -> str:
    d = _load(VALID / "block_cg_nside64.json")
    c = d["config"]
    ks = [k for k in c["k"] if k > 1]
    body = []
    for res in d["results"]:
        for tol in c["tol"]:
            cells = [res["nrec"], _tol(tol)]
            for k in ks:
                r = next(x for x in res["rows"] if x["k"] == k and x["tol"] == tol)
                cells.append(f"{r['batch']['iterations']} → {r['block']['iterations']}")
            body.append(cells)
    out = [f"nside {c['nside']}, {c['ndet']} detectors × {c['npointings']} pointings, "
           f"{c['precision']}; iterations of the whole batch, independent → block "
           "(`validation/results/block_cg_nside64.json`)", ""]
    return "\n".join(out + _table(["nrec", "tol"] + [f"k = {k}" for k in ks], body))


def _pct(x: float) -> str:
    return f"{x:.2g}" if x >= 0.1 else f"{x:.2f}"


def pcg_tolerance() -> str:
    d = _load(VALID / "pcg_tolerance.json")
    res = {r["nrec"]: r for r in d["results"]}
    residuals = [r["residual"] for r in next(iter(res.values()))["rows"]]
    body = []
    for resid in residuals:
        cells = [_tol(resid)]
        for r in res.values():
            row = next(x for x in r["rows"] if x["residual"] == resid)
            err = row["error_over_noise"]          # (nmap, 3) per map and Stokes
            i = max(e[0] for e in err) * 100
            qu = max(max(e[1:]) for e in err) * 100
            cells.append(f"{row['iterations']}: {_pct(i)} / {_pct(qu)}")
        body.append(cells)
    header = ["residual"] + [f"nrec {n}: iterations, I / Q,U [%] (converged: "
                             f"{r['niter_ref']} it. to {_tol(r['tol_ref'])})"
                             for n, r in res.items()]
    c = d["config"]
    out = [f"nside {c['nside']}, {c['ndet']} detectors × {c['npointings']} pointings; the "
           "largest error of the iterate, in % of the noise RMS per pixel on the patch "
           "(`validation/results/pcg_tolerance.json`)", ""]
    return "\n".join(out + _table(header, body))


def preconditioners() -> str:
    body = []
    for name in ("preconditioners_nside64_deflation.json",
                 "preconditioners_nside64_nrec2.json"):
        d = _load(VALID / name)
        for res in d["results"]:
            for r in res["rows"]:
                it = r["iterations"]
                body.append([res["nrec"], r["method"],
                             " / ".join(str(it[t]) for t in ("0.0001", "1e-06", "1e-08")),
                             f"{r['seconds_per_iteration']:.3f}"])
    c = d["config"]
    out = [f"nside {c['nside']}, {c['ndet']} detectors × {c['npointings']} pointings, "
           "float32 (`validation/results/preconditioners_*.json`)", ""]
    return "\n".join(out + _table(["nrec", "preconditioner", "iterations to 1e-4 / 1e-6 / "
                                   "1e-8", "s / iteration"], body))


def _sigma(row) -> str:
    nested = row["nested"]
    if nested["fisher"] is not None:
        return f"{nested['fisher']:.4f}"
    err = nested["error"] or ""
    if "Fisher matrix not positive definite" in err:
        return "n/a (Fisher < 0)"
    if "Cholesky failed" in err:
        return f"n/a ({nested.get('n') or _vector_size(err)} > {row['nreal'] - 1})"
    return "n/a"


def _vector_size(err: str) -> str:
    return err.split("(")[1].split("×")[0] if "×" in err else "?"


def sigma_r() -> str:
    """The σ(r) table of the full-scale study: Fisher σ(r) per case and covariance."""
    d = _load(VALID / "sigma_r_vs_nreal_full.json")
    from qubic_cl.workflows.cases import CASES
    rows = {(r["case"], r["nreal"], r["method"]): r for r in d["rows"]}
    lo, hi = min(d["nreal"]), max(d["nreal"])
    body = []
    for case in d["cases"]:
        mc = rows[(case, hi, "mc")]
        n = mc["nested"]
        if n["fisher"] is not None:
            p = n["n"]
            hartlap = f"{n['fisher'] * math.sqrt((hi - 1) / (hi - p - 2)):.4f}"
        else:
            hartlap = "-"
        knox = f"{rows[(case, lo, 'knox')]['nested']['fisher']:.4f} → " \
               f"{rows[(case, hi, 'knox')]['nested']['fisher']:.4f}"
        body.append([f"{case} {CASES[case].title}", f"{d['paper_sigma_r'][str(case)]:.4f}",
                     _sigma(rows[(case, 20, "paper")]), _sigma(rows[(case, hi, "paper")]),
                     _sigma(mc), hartlap, knox])
    header = ["case", "paper", "`paper` at 20", f"`paper` at {hi}", f"`mc` at {hi}",
              f"`mc` at {hi} × Hartlap", f"`knox` ({lo} → {hi})"]
    out = ["Fisher σ(r); n/a where the covariance gives no σ "
           "(`validation/results/sigma_r_vs_nreal_full.json`)", ""]
    return "\n".join(out + _table(header, body))


def _pm(row) -> str:
    err = row.get("r_bias_error")
    return f"{row['r_bias']:+.4f}" + (f" ± {err:.4f}" if err is not None else "")


def _scan_seconds(d) -> float:
    """The seconds a scan's stages cost: its ``stage_seconds`` total, or the sum over its
    rows (each nrec's noise Monte-Carlo once) in files that do not record it."""
    if "stage_seconds" in d:
        return d["stage_seconds"]["total"]
    noise = {r["nrec"]: r["stage_seconds"].get("noise") or 0.0 for r in d["rows"]}
    return sum(noise.values()) + sum(r["stage_seconds"].get(k) or 0.0 for r in d["rows"]
                                     for k in ("sky_reconstruction", "spectra", "fit"))


def _scan_table(name: str) -> str:
    """One scan (``validation/results/scan_<name>.json``, written by ``qubic-cl scan``)."""
    d = _load(VALID / f"scan_{name}.json")
    body = []
    for r in d["rows"]:
        s = r.get("stage_seconds", {})
        sec = " / ".join("-" if s.get(k) is None else f"{s[k]:.0f}"
                         for k in ("noise", "sky_reconstruction", "spectra", "fit"))
        fis = "-" if r.get("sigma_r_fisher") is None else f"{r['sigma_r_fisher']:.4f}"
        shift = "-" if r.get("r_shift_vs_mbb") is None else \
            f"{r['r_shift_vs_mbb']:+.4f} ± {r['r_shift_vs_mbb_error']:.4f}"
        body.append([r["sky"], r["nrec"], _pm(r), shift, f"{r['sigma_r']:.4f}", fis,
                     f"{r['r_total']:.4f}", f"{r['chi2_best']:.1f} / {r['ndof']}", sec])
    header = ["sky", "nrec", "r bias (± MC scatter)", "shift from mbb", "σ(r) emcee",
              "σ(r) Fisher",
              "√(bias² + σ²)", "χ² / dof", "seconds: noise / sky / spectra / fit"]
    note = (f"covariance `{d['covariance']}`, {d['nreal']} noise realisations, QUBIC + "
            f"Planck {d['planck_channels']} GHz; the stages cost "
            f"{_scan_seconds(d) / 60:.0f} min in all "
            f"(`validation/results/scan_{name}.json`)")
    return "\n".join([note, ""] + _table(header, body))


def scan_small() -> str:
    return _scan_table("small")


def scan_full() -> str:
    return _scan_table("full")


def fmm_vs_cmm() -> str:
    """FMM (the scan's cases 3 / 4) against CMM (the CMB component's BB) on the small
    configuration (``validation/results/fmm_vs_cmm_small.json``, validation/fmm_vs_cmm.py)."""
    d = _load(VALID / "fmm_vs_cmm_small.json")
    body = []
    for r in d["rows"]:
        s = r["stage_seconds"]
        if r["method"] == "CMM":
            method, beta = "CMM (CMB component)", f"{r['beta_d_fitted']:.4f}"
            its = (f"{r['outer_steps']} β steps, {sum(r['fit_pcg_iterations'])} PCG it.; "
                   f"noise {r['noise_pcg_iterations']} block it.")
            keys = ("sky_fit", "noise", "spectra", "fit")
        else:
            method = f"FMM nrec {r['nrec']} + Planck (case {r['case']})"
            beta, its = f"{r.get('beta_d', 1.54)} (fixed)", "-"
            keys = ("sky_reconstruction", "noise", "spectra", "fit")
        sec = [s.get(k) or 0.0 for k in keys]
        shift = "-" if r.get("r_shift_vs_mbb") is None else \
            f"{r['r_shift_vs_mbb']:+.4f} ± {r['r_shift_vs_mbb_error']:.4f}"
        body.append([r["sky"], method, _pm(r), shift, f"{r['sigma_r']:.4f}",
                     f"{r['sigma_r_fisher']:.4f}", f"{r['r_total']:.4f}",
                     f"{r['chi2_best']:.3g} / {r['ndof']}", beta, its,
                     " / ".join(f"{x:.0f}" for x in sec) + f" ({sum(sec):.0f})"])
    header = ["sky", "method", "r bias (± MC scatter)", "shift from mbb", "σ(r) emcee",
              "σ(r) Fisher", "√(bias² + σ²)", "χ² / dof", "β_d", "iterations",
              "seconds: sky / noise / spectra / fit (total)"]
    diag = "".join(f"; the CMB map of a CMM model without dust ({x['sky']} sky, noise "
                   f"diagnostic): σ(r) {x['sigma_r']:.4f}" for x in d.get("diagnostics", []))
    note = (f"covariance `{d['covariance']}`, {d['nreal']} noise realisations{diag} "
            "(`validation/results/fmm_vs_cmm_small.json`)")
    return "\n".join([note, ""] + _table(header, body))


def cmm_dust_models() -> str:
    """Constant β_d, a β_d map and the blind column on scan skies, noiseless
    (``validation/results/cmm_dust_models_small.json``, validation/cmm_dust_models.py)."""
    d = _load(VALID / "cmm_dust_models_small.json")
    body = []
    for r in d["rows"]:
        beta = r["beta_d"]
        if r["mode"] == "beta-map":
            vals = [b for b in beta if b is not None]
            beta = f"{min(vals):.3f}–{max(vals):.3f} ({len(vals)} regions)"
        elif beta is None:
            beta = "-"
        else:
            beta = f"{beta:.4f}"
        res, rms = r["cmb_residual_rms_qu"], r["cmb_rms_qu"]
        body.append([r["sky"], r["mode"], f"{r['r_shift']:+.5f}",
                     f"{res[0]:.3f} / {res[1]:.3f} ({100 * res[0] / rms[0]:.0f} %)", beta,
                     f"{r['trials']} / {r['pcg_iterations']}", f"{r['seconds']:.0f}"])
    header = ["sky", "fit", "shift of r (noiseless)", "CMB Q / U residual [µK] (of RMS)",
              "β_d", "trials / PCG it.", "s"]
    return "\n".join([f"nside_beta {d['nside_beta']}, PCG to {_tol(d['fit_tol'])} "
                      "(`validation/results/cmm_dust_models_small.json`)", ""]
                     + _table(header, body))


def configuration() -> str:
    return config_reference.markdown()


TABLES = {"montecarlo": montecarlo, "operator": operator, "operator-widths": operator_widths,
          "mpi": mpi,
          "forecast-stages": forecast_stages, "block-cg": block_cg,
          "pcg-tolerance": pcg_tolerance, "preconditioners": preconditioners,
          "sigma-r": sigma_r, "config-reference": configuration,
          "scan-small": scan_small}
if (VALID / "scan_full.json").is_file():
    TABLES["scan-full"] = scan_full
if (VALID / "fmm_vs_cmm_small.json").is_file():
    TABLES["fmm-vs-cmm"] = fmm_vs_cmm
if (VALID / "cmm_dust_models_small.json").is_file():
    TABLES["cmm-dust-models"] = cmm_dust_models


def render(name: str) -> str:
    """The Markdown of the table ``name`` (a key of ``TABLES``)."""
    if name not in TABLES:
        raise KeyError(f"no generated table {name!r} (known: {', '.join(sorted(TABLES))})")
    return TABLES[name]()


def cli_reference() -> str:
    """Every verb of ``qubic-cl`` with its options and their help, from the parser."""
    import argparse

    from qubic_cl.cli_parser import build_parser
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    helps = {a.dest: a.help for a in sub._choices_actions}
    out = []
    for verb, p in sub.choices.items():
        text = (helps.get(verb) or "").rstrip(".")
        out += [f"### `qubic-cl {verb}`", "", text[:1].upper() + text[1:] + ".", ""]
        rows = []
        for a in p._actions:
            if isinstance(a, argparse._HelpAction):
                continue
            name = ", ".join(a.option_strings) if a.option_strings else a.dest.upper()
            if a.metavar and a.option_strings:
                name += f" {a.metavar}"
            rows.append([f"`{name}`", (a.help or "").replace("|", "\\|")])
        out += (_table(["argument", "meaning"], rows) if rows else ["No options."]) + [""]
    return "\n".join(out)


TABLES["cli-reference"] = cli_reference


def file_formats() -> str:
    """The format versions the readers of this qubic_cl accept, from their constants."""
    from qubic_cl import io, pointing_io
    rows = [["`tod.h5`", f"`{io.TOD_FORMAT}`", io.TOD_FORMAT_VERSION, "`qubic_cl.io`"],
            ["`pointing.h5`", "`qubic_cl pointing`", pointing_io.FORMAT_VERSION,
             "`qubic_cl.pointing_io`"]]
    out = ["Format versions written and read by this qubic_cl (a file of a newer version is "
           "refused, naming it; the [changelog](changelog.md) lists the changes):", ""]
    return "\n".join(out + _table(["file", "`format`", "`format_version`", "module"], rows))


TABLES["file-formats"] = file_formats


def changelog() -> str:
    """CHANGELOG.md of the repository root, as the site's changelog page."""
    return (ROOT / "CHANGELOG.md").read_text()


TABLES["changelog"] = changelog


# --- the READMEs beside the results --------------------------------------------------------

#: files whose blocks ``<!-- generated: NAME -->`` … ``<!-- end: NAME -->`` hold tables
READMES = [ROOT / "benchmarks" / "README.md"]


def refresh(text: str) -> str:
    """``text`` with every generated block rewritten from the result files."""
    import re
    block = re.compile(r"(<!-- generated: ([a-z-]+) -->\n).*?(<!-- end: \2 -->)", re.DOTALL)
    return block.sub(lambda m: f"{m.group(1)}\n{render(m.group(2))}\n\n{m.group(3)}", text)


def main() -> None:
    """Rewrite the generated blocks of ``READMES`` (run after adding a result)."""
    for path in READMES:
        text = path.read_text()
        new = refresh(text)
        if new != text:
            path.write_text(new)
            print(f"updated {path.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
