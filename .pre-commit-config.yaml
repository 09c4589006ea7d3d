# The CI's style and type checks (.ci/run), run by `pre-commit` before each commit. Local
# hooks: they use the ruff and pyright of the dev extra (`pip install -e ".[dev]"`), the
# versions CI uses, and need no download.
repos:
  - repo: local
    hooks:
      - id: ruff-format
        name: ruff format --check
        entry: ruff format --check
        language: system
        types: [python]
      - id: ruff-check
        name: ruff check
        entry: ruff check
        language: system
        types: [python]
      - id: pyright
        name: pyright
        entry: pyright
        language: system
        types: [python]
        pass_filenames: false
