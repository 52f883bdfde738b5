# The documentation site: `make docs` (mkdocs build --strict) writes it into site/.
# Pages are docs/*.md; docs/configuration.md is generated (tools/gen_config_reference.py).
site_name: piezojax
site_description: >-
  A differentiable JAX simulator of a piezoelectric actuator with Bouc-Wen hysteresis under a
  nonlinear observer and a barrier-Lyapunov saturated force controller.
docs_dir: docs
site_dir: site
strict: true

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - toc.follow

nav:
  - Home: index.md
  - The model: model.md
  - Simulation: simulation.md
  - Configuration reference: configuration.md
  - Identification: identification.md
  - Tuning: tuning.md
  - Sweeps: sweeps.md
  - Attacks: attacks.md
  - Export to C: export.md
  - Performance: performance.md
  - Benchmark results: benchmarks.md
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
            docstring_style: sphinx
            show_source: false
            show_root_heading: true
            show_root_full_path: false
            show_symbol_type_heading: true
            members_order: source
            filters: ["!^_"]
            heading_level: 3
            merge_init_into_class: true
            separate_signature: true
            show_signature_annotations: true

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: [.]
      check_paths: true

extra_javascript:
  - javascripts/mathjax.js
  - https://cdn.jsdelivr.net/npm/mathjax@3/es5/tex-mml-chtml.js

# Broken links and anchors fail the (strict) build.
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
