site_name: driftswarm
site_description: Displacement-consensus formation control, one OS process per agent over Zenoh, checked against closed-form theory.
docs_dir: docs
site_dir: site
strict: true
validation:          # every kind of broken link is a warning, so --strict fails on it
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

theme:
  name: material
  font: false          # no Google Fonts: the site builds and reads offline
  features:
    - navigation.sections
    - content.code.copy

nav:
  - Home: index.md
  - Quickstart: quickstart.md
  - Commands: commands.md
  - Command line: cli.md
  - Scenario format: scenario-format.md
  - Theory: theory.md
  - Faults: faults.md
  - Bodies: bodies.md
  - Viewing: viewing.md
  - Runs as data: runs.md
  - Deployment and security: deployment.md
  - Security model: security.md
  - Benchmarks: benchmarks.md
  - Architecture: architecture.md
  - API reference: api.md

hooks:
  - docs/hooks.py

exclude_docs: |
  hooks.py
  griffe_roles.py

markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.highlight

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          # static analysis (griffe) finds the package here; it must see every
          # subpackage under driftswarm/ (with a package-dir mapping: the strict
          # editable install's link tree under build/)
          paths: [.]
          options:
            extensions:
              - docs/griffe_roles.py:SphinxRoles
            docstring_style: numpy
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            members_order: source
            heading_level: 3
