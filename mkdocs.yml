# The documentation site: `make docs` builds it into site/ with `mkdocs build --strict` (every warning an error).
site_name: safevar
site_description: Safe policy learning with constrained return variance
docs_dir: docs
site_dir: site
strict: true
exclude_docs: |
  /hooks/

# benchmarks/RESULTS.md and the PNGs it shows are published from benchmarks/ as they are (docs/hooks/benchmarks.py).
hooks:
  - docs/hooks/benchmarks.py

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight
  palette:
    - scheme: default
      toggle:
        icon: material/brightness-7
        name: dark mode
    - scheme: slate
      toggle:
        icon: material/brightness-4
        name: light mode

markdown_extensions:
  - admonition
  - attr_list
  - def_list
  - footnotes
  - tables
  - toc:
      permalink: true
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.details
  - pymdownx.highlight
  - pymdownx.inlinehilite
  - pymdownx.superfences

extra_javascript:
  - javascripts/mathjax.js
  - https://cdn.jsdelivr.net/npm/mathjax@3/es5/tex-mml-chtml.js

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [src]
          options:
            extensions:
              - docs/hooks/sphinx_roles.py:SphinxRoles
            docstring_style: google
            # Some Args sections document several parameters on one line ("values, sigmas: ..."), which the Google
            # parser reads as one unknown name; the text is right, so these two checks stay off.
            docstring_options:
              warn_unknown_params: false
              warn_missing_types: false
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            heading_level: 2
            members_order: source
            filters: ["!^_"]
            show_signature_annotations: true
            separate_signature: true
            merge_init_into_class: true

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - The method: method.md
  - Agents:
      - Safe Actor-Critic (tabular): agents/safe-ac.md
      - Safe Option-Critic (tabular): agents/safe-oc.md
      - Safe PPO and MVPI: agents/safe-ppo.md
      - Deep Safe Option-Critic: agents/deep-safe-oc.md
  - Environments: environments.md
  - The exact risk frontier: frontier.md
  - Experiments and sweeps: experiments.md
  - Statistics and reports: statistics.md
  - Reproducing the paper: reproducing.md
  - Benchmarks:
      - Overview: benchmarks.md
      - Full record (benchmarks/RESULTS.md): benchmarks/RESULTS.md
  - How it is built: architecture.md
  - Background (the authors' runs): background.md
  - API reference:
      - Overview: api/index.md
      - Environments: api/envs.md
      - Exact evaluation: api/exact.md
      - Maths: api/maths.md
      - Tabular agents: api/tabular.md
      - Deep agents: api/deep.md
      - Analysis: api/analysis.md
      - Experiments and sweeps: api/experiments.md
      - Configs and files: api/config.md
