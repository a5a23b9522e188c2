site_name: ergodic_sddp
site_description: Ergodic exploration under stochastic sensor dynamics, S-DDP and DDP on JAX
docs_dir: docs
site_dir: site
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
    - search.suggest
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - The paper's study: paper-study.md
  - Your own problems: problems.md
  - Beyond the paper: beyond.md
  - Search:
      - Searching for targets: searching.md
      - The choices: search.md
  - Sweeps on Dask: sweeps.md
  - Decisions: decisions.md
  - Benchmarks:
      - Today: benchmarks.md
      - History: benchmarks-history.md
  - Reference:
      - Architecture: architecture.md
      - API: api.md
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [src]
          options:
            # the docstrings' reST roles (:class:`Solution`) as links to this reference or as code
            extensions:
              - tools/griffe_roles.py:ReSTRoles
            docstring_style: google
            # the pytree dataclasses' fields are their constructor's arguments, which griffe does not
            # see through the decorator; arrays are typed by shape in the prose, not annotations
            docstring_options:
              warn_unknown_params: false
              warn_missing_types: false
            merge_init_into_class: true
            show_source: false
            show_root_heading: true
            members_order: source
            filters: ["!^_"]
validation:
  links:
    not_found: warn
    anchors: warn
