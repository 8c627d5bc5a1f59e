site_name: torchvertex
site_description: Batched 3D vertex-model simulations of epithelial sheets in PyTorch
repo_url: https://github.com/torchvertex/torchvertex
edit_uri: ""
strict: true

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight

exclude_docs: |
  hooks/

hooks:
  - docs/hooks/repo_links.py

validation:
  nav:
    omitted_files: warn
    not_found: warn
  links:
    not_found: warn
    anchors: warn
    absolute_links: warn
    unrecognized_links: warn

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
          paths: ["."]
          options:
            docstring_style: google
            docstring_options:
              warn_unknown_params: false
              warn_missing_types: false
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            members_order: source
            filters: ["!^_"]
            merge_init_into_class: true
            show_signature_annotations: true
            separate_signature: true

nav:
  - Home: index.md
  - Physics: physics.md
  - Tutorials:
      - 1. A first budding ensemble: tutorials/first-budding.md
      - 2. The pinch-off phase diagram: tutorials/phase-diagram.md
      - 3. Statistics of T1 outcomes: tutorials/t1-statistics.md
      - 4. Buckling and λ_m: tutorials/buckling.md
      - 5. Gradients and inverse design: tutorials/inverse-design.md
      - 6. Clusters and resuming: tutorials/cluster.md
  - How-to:
      - Running experiments and sweeps: running.md
      - Your own sheets: howto/own-sheets.md
      - Your own patterns: howto/own-patterns.md
      - Outputs and file formats: howto/outputs.md
      - Troubleshooting: howto/troubleshooting.md
      - Gradients: gradients.md
      - Performance: performance.md
  - API reference:
      - torchvertex: api/index.md
      - Tissues and geometry: api/tissue.md
      - Energy and parameters: api/energy.md
      - Dynamics: api/dynamics.md
      - Topology changes: api/topology.md
      - Stability and gradients: api/stability.md
      - Runs, sweeps and statistics: api/runs.md
      - Files and figures: api/files.md
      - Studies: api/studies.md
