# The documentation site: `make docs` (docs/build_site.py stages README and docs/, executes the
# notebooks, then runs `mkdocs build --strict`, which fails on a broken link or reference).
site_name: ncs-cosim
site_description: Event- and self-triggered robust MPC over a real network (Zenoh), recorded to MCAP, replayed in Rerun.
docs_dir: build/site-src
site_dir: build/docs
use_directory_urls: false
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: numpy
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            members_order: source
            heading_level: 2
            filters: ["!^_"]
markdown_extensions:
  - tables
  - admonition
  - toc:
      permalink: true
  - pymdownx.superfences
validation:
  omitted_files: warn
  absolute_links: info
  unrecognized_links: warn
  anchors: info
nav:
  - Home: index.md
  - User guide: guide.md
  - Results: results.md
  - Security, hosts and faults: security.md
  - Benchmarks and limits: benchmarks.md
  - Development: development.md
  - Notebooks:
      - "Table 2.1 and a front": notebooks/table-2-1-and-a-front.md
      - "Your own system": notebooks/your-own-system.md
  - Guide:
      - Co-simulation: cosim.md
      - Recording format: recording-format.md
      - Replay: replay.md
      - Verify: verify.md
      - Traces: traces.md
      - Chapter 3: chapter3.md
      - Wire contract: wire-contract.md
  - API reference: api.md
