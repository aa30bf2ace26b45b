site_name: jaxyield
site_description: Ductile and brittle yielding of amorphous materials, on JAX
docs_dir: docs
site_dir: site
strict: true

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - User guide: guide.md
  - Models:
      - Fluidity: models/fluidity.md
      - Elastoplastic (EPM): models/epm.md
      - Soft glassy rheology (SGR): models/sgr.md
  - Phase diagrams: phase-diagrams.md
  - Stability: stability.md
  - Fitting: fitting.md
  - Command line: cli.md
  - Notebooks:
      - Fluidity: notebooks/01_fluidity.ipynb
      - Elastoplastic model: notebooks/02_epm.ipynb
      - Phase diagrams: notebooks/03_phase_diagrams.ipynb
      - SGR: notebooks/04_sgr.ipynb
      - Stability and fitting: notebooks/05_stability_and_fitting.ipynb
  - Validation: validation.md
  - Reliability: reliability.md
  - Benchmarks: benchmarks.md
  - Design: design.md
  - Development: development.md
  - API reference: api.md
  - Changelog: changelog.md

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
  not_found: warn

markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.highlight
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true

plugins:
  - search
  - mkdocs-jupyter:
      execute: false
      include_source: true
  - mkdocstrings:
      handlers:
        python:
          paths: ["."]
          options:
            docstring_style: null
            show_source: false
            show_signature_annotations: true
            separate_signature: true
            members_order: source
            filters: ["!^_"]
