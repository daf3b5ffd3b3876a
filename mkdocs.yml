# The documentation site: `pip install -e ".[docs]" && mkdocs build --strict` (CI runs it),
# `mkdocs serve` to browse it. API pages are generated from the docstrings (mkdocstrings).
site_name: dgtorch
site_description: Deep-Grid MAP-Elites and noisy Quality-Diversity on PyTorch tensors
docs_dir: docs
site_dir: site
theme:
  name: mkdocs
  navigation_depth: 3
strict: true
# docs/reproduction, beyond and hexapod_dart link to the studies, docs/benchmarks to benchmarks/results:
# their reports and figures are pages of the site, their run data not
exclude_docs: |
  *.json
  *.npz
  part-*/
  *.py
  __pycache__/
validation:  # strict: each warning fails the build
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
markdown_extensions:
  - toc:
      permalink: true
  - admonition
  - tables
  - fenced_code
plugins:
  - search
  - autorefs
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            docstring_options:
              # types live in the signatures' annotations, not in the docstrings
              warn_missing_types: false
              # a Returns section is one value, its description wrapped over several lines
              returns_multiple_items: false
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            heading_level: 2
            members_order: source
            filters: ["!^_"]
            show_signature_annotations: true
            merge_init_into_class: true
            show_if_no_docstring: false
nav:
  - Home: index.md
  - Tutorials:
      - Your own task and grid: tutorials/custom_task.md
      - Replications and metrics: tutorials/replications.md
      - A figure of the paper: tutorials/paper_figure.md
      - Ask and tell: tutorials/ask_tell.md
      - Your problem, in your units: tutorials/your_units.md
  - API:
      - Containers: api/containers.md
      - Grids: api/grids.md
      - Selection: api/selection.md
      - Variation: api/variation.md
      - Noise and tasks: api/noise_and_tasks.md
      - Evaluation protocols: api/protocols.md
      - Loop and variants: api/loop.md
      - Metrics: api/metrics.md
      - Experiments and settings: api/experiments.md
      - "Ray: evaluation and sweeps": api/distributed.md
      - Interfaces: api/interfaces.md
      - Native kernels: api/kernels.md
  - Notes:
      - Running experiments: running.md
      - The library at a glance: library.md
      - Coming from pyribs: pyribs.md
      - Architecture: architecture.md
      - Variants: variants.md
      - The arm: arm.md
      - The hexapod: hexapod.md
      - "The hexapod against DART": hexapod_validation.md
      - "The hexapod: performance": hexapod_performance.md
      - "The hexapod: one step against DART": hexapod_dart/results/hexapod_step_check.md
      - "The hexapod against a DART ensemble": hexapod_dart/results/hexapod_ensemble.md
      - "Ray: evaluation and sweeps": ray.md
      - Reproducing the paper: paper_reproduction.md
      - "Reproduction: results": reproduction/results/results.md
      - "Reproduction: adaptive sampling vs the reference code": reproduction/results/adaptive_vs_reference.md
      - "Reproduction: the hexapod under coulomb": reproduction/results-coulomb/results.md
      - Performance: performance.md
      - Correctness: correctness.md
      - Reference and deviations: deviations.md
