site_name: jaxfish
site_description: Differentiable, batched simulation and fitting of adaptive internal-model tracking in weakly electric fish.
site_author: the jaxfish authors
# The repository's address comes from the environment of the build (CI sets it), so that no
# address is guessed here; without it the header has no repository link.
repo_url: !ENV [JAXFISH_REPO_URL, null]

strict: true  # every warning (broken link, unresolved API reference) fails the build
# The README's figures (drawn by the CLI and scripts, committed in docs/): no page shows
# them, each example page draws its own at build time.
exclude_docs: |
  /*.png

theme:
  name: material
  # The system's fonts: no request to a font CDN (the site works offline).
  font: false
  features:
    - navigation.sections
    - toc.integrate
    - header.autohide
  palette:
    - scheme: default
      primary: white
      accent: amber
      toggle:
        icon: material/weather-night
        name: Switch to dark mode
    - scheme: slate
      primary: black
      accent: amber
      toggle:
        icon: material/weather-sunny
        name: Switch to light mode
  icon:
    logo: material/fish

markdown_extensions:
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.superfences
  - pymdownx.details
  - admonition
  - pymdownx.snippets:  # docs/changelog.md includes CHANGELOG.md
      base_path: [.]
      check_paths: true
  - toc:
      permalink: "¤"
      toc_depth: 4

extra_javascript:
  - javascripts/mathjax.js  # configuration first: arithmatex's \( \) and \[ \] delimiters
  # Served from the site, no CDN: scripts/docs_hooks.py copies it from the docs extra's
  # django-static-mathjax package (MathJax 3, SVG output: one file, no web fonts).
  - javascripts/mathjax/tex-svg.js

# MathJax from a package, the example pages' cache and the data directory (see the module).
hooks:
  - scripts/docs_hooks.py

plugins:
  - search
  # Runs the ```python exec="on" blocks of the example pages while building, so each page
  # shows the figures and printed output of its own code.
  - markdown-exec
  - mkdocstrings:
      handlers:
        python:
          paths: [.]  # document the checkout, not whatever jaxfish is installed
          options:
            heading_level: 4
            inherited_members: false
            members_order: source
            show_bases: false
            show_if_no_docstring: true
            show_root_heading: true
            show_root_full_path: true
            show_signature_annotations: true
            separate_signature: true
            show_source: false
            show_symbol_type_heading: true
            show_symbol_type_toc: true
            docstring_style: null

nav:
  - index.md
  - getting-started.md
  - conventions.md
  - Examples:
      - examples/fig3.md
      - examples/sweep.md
      - examples/fitting.md
      - examples/stability.md
      - examples/sum-of-sines.md
      - examples/compare.md
  - cli.md
  - extending.md
  - API:
      - api/model.md
      - api/simulate.md
      - api/frequency.md
      - api/sweep.md
      - api/fitting.md
      - api/data.md
      - api/stability.md
      - api/sum-of-sines.md
      - api/identifiers.md
      - api/loewner.md
      - api/compare.md
      - api/configure.md
  - development.md
  - changelog.md
  - cite.md
