# pre-commit hooks: the same checks .ci/run makes before the tests.
#   pip install -e '.[test]' pre-commit && pre-commit install
# Every hook runs the tool installed in the project's environment (language: system), so
# pre-commit downloads nothing and the versions are the ones pyproject.toml pins.
repos:
  - repo: local
    hooks:
      - id: ruff-format
        name: ruff format
        entry: ruff format
        language: system
        types: [python]
      - id: ruff-check
        name: ruff check
        entry: ruff check --fix
        language: system
        types: [python]
      - id: mypy
        name: mypy (strict on the core and the messages)
        entry: mypy
        language: system
        pass_filenames: false
        types: [python]
      - id: import-linter
        name: import layers (lint-imports)
        entry: lint-imports
        language: system
        pass_filenames: false
        types: [python]
