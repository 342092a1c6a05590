# Documentation site: `make docs` builds it into runs/site with `mkdocs build --strict`
# (every warning fails the build). API pages are generated from the docstrings (numpy style).
site_name: mpcmerge
site_description: Prediction-aware motion planning of an automated vehicle at a highway on-ramp merge
docs_dir: docs
site_dir: runs/site
strict: true

theme:
  name: material
  features:
    - content.code.copy
    - navigation.sections
    - navigation.top
    - toc.follow
  palette:
    - scheme: default
      toggle:
        icon: material/weather-night
        name: Dark mode
    - scheme: slate
      toggle:
        icon: material/weather-sunny
        name: Light mode

# links inside the site are checked; a broken page or anchor link fails the strict build
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

nav:
  - Home: index.md
  - Quickstart: quickstart.md
  - Concepts: concepts.md
  - Architecture: architecture.md
  - Planner API: api.md
  - Pipeline:
      - Data: data.md
      - Readers: readers.md
      - Driving style: style.md
      - Prediction: prediction.md
      - Planning: planning.md
      - The road: road.md
      - Co-simulation: cosim.md
      - Sweep: sweep.md
  - Reliability: reliability.md
  - Benchmarks: benchmarks.md
  - Reproduction: reproduction.md
  - API reference:
      - Overview: api/overview.md
      - mpcmerge: api/package.md
      - mpcmerge.planning: api/planning.md
      - mpcmerge.prediction: api/prediction.md
      - mpcmerge.style: api/style.md
      - mpcmerge.data: api/data.md
      - mpcmerge.sim: api/sim.md

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.details
  - pymdownx.highlight
  - pymdownx.superfences:
      custom_fences:
        - name: mermaid
          class: mermaid
          format: !!python/name:pymdownx.superfences.fence_code_format
  - pymdownx.snippets:
      # benchmark tables are included from benchmarks/results/*.md; a missing file fails the build
      base_path: [.]
      check_paths: true

# MathJax 3 typesets the \( \) and \[ \] that arithmatex writes (loaded by the reader's browser;
# without it the equations stay readable LaTeX)
extra_javascript:
  - https://cdn.jsdelivr.net/npm/mathjax@3/es5/tex-mml-chtml.js

watch:
  - mpcmerge
  - examples
  - benchmarks/results

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: numpy
            docstring_section_style: table
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            show_symbol_type_heading: true
            show_symbol_type_toc: true
            heading_level: 2
            members_order: source
            filters: ["!^_"]
            merge_init_into_class: true
            separate_signature: true
            show_signature_annotations: true
            signature_crossrefs: true
            show_if_no_docstring: false
