# The docs site: `mkdocs serve` to preview, `mkdocs build --strict` to check (tests/test_docs.py).
site_name: bpp3d
site_description: Online 3D bin packing for palletizing robots
docs_dir: docs
strict: true

# docs/RESULTS.md, the single results page of old, is not in the nav (docs/results/ is)
not_in_nav: |
  /RESULTS.md
exclude_docs: |
  /_ext/

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.suggest
  palette:
    - scheme: default
      toggle:
        icon: material/brightness-7
        name: Dark mode
    - scheme: slate
      toggle:
        icon: material/brightness-4
        name: Light mode

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.details
  - pymdownx.superfences
  - pymdownx.highlight
  - pymdownx.inlinehilite

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [src]
          options:
            docstring_style: google
            extensions:
              - docs/_ext/rst_roles.py:RstRoles  # :class:`X` in the docstrings -> `X`
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            members_order: source
            heading_level: 2
            filters: ["!^_"]
            merge_init_into_class: true
            show_signature_annotations: true
            separate_signature: true

validation:
  nav:
    omitted_files: warn
    not_found: warn
  links:
    not_found: warn
    anchors: warn
    absolute_links: info
    unrecognized_links: warn

nav:
  - Home: index.md
  - Quickstart: quickstart.md
  - Concepts: concepts.md
  - Environment: environment.md
  - Agents and policies: agents.md
  - Lookahead (BPP-k): lookahead.md
  - Planning service protocol: protocol.md
  - Robot cell: cell.md
  - Web app: app.md
  - Results:
      - Overview: results/index.md
      - Mask and env speed: results/speed.md
      - Heuristics: results/heuristics.md
      - Stability against physics: results/physics.md
      - Agent: results/agent.md
      - Lookahead: results/lookahead.md
      - Service and cell: results/cell.md
      - What did not work: results/what-did-not-work.md
      - Reproducing every figure: reproduce.md
  - API reference:
      - api/index.md
      - Library API: api/packer.md
      - Core: api/core.md
      - Stability: api/stability.md
      - Environment: api/env.md
      - Agents: api/agents.md
      - Search: api/search.md
      - Service: api/service.md
      - App and tools: api/tools.md
