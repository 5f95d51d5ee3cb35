site_name: qubic_cl
site_description: Matrix-free OpenCL map-maker for QUBIC bolometric-interferometry spectral imaging
docs_dir: docs
site_dir: site
strict: true
exclude_docs: |
  hooks/
hooks:
  - docs/hooks/mkdocs_hooks.py
theme:
  name: material
  font: false
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight
  palette:
    - scheme: default
      primary: indigo
extra_css:
  - stylesheets/extra.css
markdown_extensions:
  - admonition
  - attr_list
  - def_list
  - footnotes
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.details
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: null
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            members_order: source
            heading_level: 4
            filters: ["!^_"]
validation:
  links:
    not_found: warn
    anchors: warn
    absolute_links: warn
    unrecognized_links: warn
nav:
  - Home: index.md
  - Installation: installation.md
  - Quick start: quickstart.md
  - User guide:
      - Configuration: configuration.md
      - Command line: cli.md
      - Map-making: mapmaking.md
      - Component map-making: cmm.md
      - Analysis: analysis.md
      - Several processes (MPI): mpi.md
      - GPUs and devices: devices.md
      - Outputs and file formats: outputs.md
      - Errors, locks and resuming: errors.md
  - Results:
      - "σ(r) at full scale": results/sigma_r.md
      - "When spectral imaging pays": results/scan.md
      - "Frequency against component map-making": results/fmm_vs_cmm.md
      - Performance: results/performance.md
      - Validation: results/validation.md
  - Reference:
      - Deviations from the reference: deviations.md
      - Architecture: architecture.md
      - Python API: api.md
      - Changelog: changelog.md
