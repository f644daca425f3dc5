site_name: momrisk-jax
site_description: Certified, differentiable moment-SOS collision-risk bounds in JAX
strict: true

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
  palette:
    - scheme: default
      toggle:
        icon: material/weather-night
        name: Dark mode
    - scheme: slate
      toggle:
        icon: material/weather-sunny
        name: Light mode

markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: "¤"
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.details
  - pymdownx.highlight
  - pymdownx.superfences

extra_javascript:
  - javascripts/mathjax.js
  - https://unpkg.com/mathjax@3/es5/tex-mml-chtml.js

plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            # The docstrings are markdown with **Arguments:** / **Returns:** (equinox's style).
            docstring_style: null
            show_root_heading: true
            show_root_full_path: true
            show_source: false
            show_signature_annotations: true
            separate_signature: true
            members_order: source
            heading_level: 3
            show_bases: false
            show_if_no_docstring: false
            filters: ["!^_"]

validation:
  links:
    not_found: warn
    anchors: warn
    absolute_links: warn
    unrecognized_links: warn

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - How it works: how-it-works.md
  - Problem files and the CLI: problem-files.md
  - Guarantees and validation: guarantees.md
  - Examples and notebooks:
      - examples.md
      - The MPC study: mpc/results.md
  - API reference:
      - risk_model, covers, certificates: api/risk_model.md
      - Models and bounds: api/models.md
      - Problems and distributions: api/problems.md
      - momrisk_jax.advanced: api/advanced.md
  - Results:
      - results/index.md
      - paper_table: results/paper_table.md
      - bench_certificates: results/bench_certificates.md
      - bench_model: results/bench_model.md
      - bench_tightness: results/bench_tightness.md
      - bench_workspace: results/bench_workspace.md
      - bench_coupled: results/bench_coupled.md
      - bench_multivariate: results/bench_multivariate.md
      - bench_atlas: results/bench_atlas.md
      - bench_default: results/bench_default.md
