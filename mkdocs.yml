# The documentation site: `make docs` builds it into site/ (`mkdocs serve` to browse it while editing).
# It builds offline: no web fonts, no social cards, no remote inventories.
site_name: formation-mpc
site_description: Distributed virtual-leader moving formation control with behavior-based MPC (Droge)
docs_dir: docs
site_dir: site
strict: true
exclude_docs: |
  hooks.py
theme:
  name: material
  font: false
  features:
    - navigation.sections
    - content.code.copy
  palette:
    - scheme: default
      toggle: {icon: material/brightness-7, name: dark mode}
    - scheme: slate
      toggle: {icon: material/brightness-4, name: light mode}
hooks:
  - docs/hooks.py
plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [src]
          options:
            extensions: [docs/hooks.py:UnitBrackets]
            docstring_style: google
            show_root_heading: true
            show_source: false
            show_if_no_docstring: false
            members_order: source
            heading_level: 2
            merge_init_into_class: true
            separate_signature: true
            show_signature_annotations: true
            filters: ["!^_"]
markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc: {permalink: true}
  - pymdownx.superfences
  - pymdownx.highlight
validation:
  omitted_files: info  # (a page not in the nav is still built and linkable)
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Paper to code: paper-to-code.md
  - The method (math): math.md
  - Python usage: api.md
  - Examples: examples.md
  - Runtime: runtime.md
  - Security model: security.md
  - Reference:
      - Scenario files: scenarios.md
      - Command line: cli.md
      - Python API: api-reference.md
