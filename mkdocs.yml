site_name: jaxapic
site_description: Hybrid particle/grid transfer schemes (PIC, FLIP, RPIC, APIC, MLS-MPM) in JAX
docs_dir: docs
strict: true
exclude_docs: |
  gen_config_table.py
theme:
  name: material
  features:
    - content.code.copy
    - navigation.sections
nav:
  - Home: index.md
  - Using jaxapic:
      - Library guide: guide.md
      - Command line: cli.md
      - Config reference: config.md
      - File formats: formats.md
  - Measurements:
      - Results: results.md
      - Benchmarks: benchmarks.md
      - Performance: performance.md
      - GPUs: gpu.md
  - The project:
      - Design: design.md
      - Testing: testing.md
      - API reference: api.md
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            show_source: false
            show_root_heading: true
            members_order: source
            heading_level: 2
markdown_extensions:
  - tables
  - toc:
      permalink: true
  - admonition
  - pymdownx.superfences
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
