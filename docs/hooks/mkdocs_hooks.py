"""MkDocs hooks (``hooks:`` in mkdocs.yml): each ``<!-- generated: NAME -->`` line of a
page is replaced, at build time, by the table ``NAME`` of ``result_tables.TABLES`` (the
configuration reference from ``qubic_cl/config.py``, the result tables from the JSON
files of ``benchmarks/results/`` and ``validation/results/``), so that no table of the
site is typed by hand."""
from __future__ import annotations

import re
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import result_tables  # noqa: E402

MARKER = re.compile(r"^<!-- generated: ([a-z-]+) -->$", re.MULTILINE)


def on_page_markdown(markdown, page, config, files):
    return MARKER.sub(lambda m: result_tables.render(m.group(1)), markdown)


#: figures of the result folders shown by the pages, served under figures/
FIGURES = ["validation/results/sigma_r_vs_nreal_full.png",
           "validation/results/sigma_r_vs_nreal_small.png",
           "validation/results/pcg_tolerance.png",
           "validation/results/namaster_covariance.png",
           "validation/results/scan_small.png",
           "validation/results/scan_full.png",
           "validation/results/fmm_vs_cmm_small.png"]


def on_files(files, config):
    from mkdocs.structure.files import File

    root = Path(__file__).resolve().parents[2]
    for rel in FIGURES:
        path = root / rel
        files.append(File.generated(config, f"figures/{path.name}", abs_src_path=str(path)))
    return files
