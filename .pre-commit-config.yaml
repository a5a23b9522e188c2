# Contributors: `pip install pre-commit && pre-commit install`; then every commit runs the checks of
# `make lint` (the same tools and settings as CI: pyproject.toml's [tool.ruff] and [tool.mypy]) on the
# files it changes. The tools come from the environment `make setup` made (the `test` extra).
repos:
  - repo: local
    hooks:
      - id: ruff-check
        name: ruff check
        entry: ruff check --force-exclude --fix
        language: system
        types: [python]
        files: ^(src|benchmarks|tools)/
      - id: ruff-format
        name: ruff format
        entry: ruff format --force-exclude
        language: system
        types: [python]
        files: ^(src|benchmarks|tools)/
      - id: mypy
        name: mypy
        entry: mypy
        language: system
        pass_filenames: false  # the whole package: a change in one module can break its callers' types
        files: ^src/
