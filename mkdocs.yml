site_name: ctjax
site_description: Character Transfer (Kato et al.) in JAX, differentiable end to end, with a command line for artists' rigs.
repo_name: ctjax
docs_dir: docs
strict: true

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight

nav:
  - Getting started: index.md
  - The method: method.md
  - User guide:
      - The command line and files: cli.md
      - Files from others: files-from-others.md
      - Whole heads: heads.md
      - The two methods: methods.md
      - The default method's results: default-method-results.md
      - Gradients: gradients.md
      - Scaling out: scale.md
  - Notebooks:
      - Quickstart: notebooks/01_quickstart.ipynb
      - Gradients through the pipeline: notebooks/02_gradients.ipynb
      - Learned coefficients: notebooks/03_learned_coefficients.ipynb
  - API reference: api.md
  - Benchmarks: benchmarks.md
  - Architecture: architecture.md
  - Design notes:
      - Design notes: design-notes.md
      - Measurements behind the code: notes.md

# notebooks/ is a link to the repository's notebooks/ folder: its runner is not a page
exclude_docs: |
  notebooks/run.py

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.highlight
  - pymdownx.superfences:
      custom_fences:
        - name: mermaid
          class: mermaid
          format: !!python/name:pymdownx.superfences.fence_code_format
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
            show_source: false
            show_root_heading: true
            show_root_full_path: false
            docstring_style: google
            members_order: source
            heading_level: 3

extra_javascript:
  - javascripts/mathjax.js
  - https://cdn.jsdelivr.net/npm/mathjax@3/es5/tex-mml-chtml.js

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
