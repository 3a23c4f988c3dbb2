# Local hooks: they call the ruff and mypy installed in the environment (pip install -c
# constraints.txt ".[dev]"), so pre-commit downloads nothing. Run with that venv on PATH:
#   . .venv/bin/activate && pre-commit install
# The same checks run in .ci/run.
repos:
  - repo: local
    hooks:
      - id: ruff-check
        name: ruff check
        entry: ruff check --force-exclude
        language: system
        types_or: [python, pyi]
        files: ^(core|webapp|hvslab)/
      - id: ruff-format
        name: ruff format
        entry: ruff format --force-exclude
        language: system
        types_or: [python, pyi]
        files: ^(core|webapp|hvslab)/
      - id: mypy
        name: mypy
        # the whole of core, webapp and hvslab ([tool.mypy] files), not just the staged files:
        # a change can break a caller it does not touch
        entry: mypy
        language: system
        types_or: [python, pyi]
        files: ^(core|webapp|hvslab)/
        pass_filenames: false
