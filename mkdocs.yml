# The docs site: `make docs` (mkdocs build --strict) builds it into roa-gym-out/site/; `mkdocs serve` to browse.
# Offline: no plugin fetches anything at build time, and the theme loads no web fonts.
site_name: roa_gym
site_description: Region-of-attraction (ROA) radii of trained RL policies, by PGD attacks over initial states.
docs_dir: docs
site_dir: roa-gym-out/site
exclude_docs: |
  hooks.py
hooks:
  - docs/hooks.py

theme:
  name: material
  font: false
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy

nav:
  - Home: index.md
  - User guide: guide.md
  - Bare gymnasium ids: bare-ids.md
  - Leaderboard website: leaderboard-site.md
  - Agents from anywhere: agents-from-anywhere.md
  - Method: method.md
  - Results:
      - results/index.md
      - The paper, reproduced: results/paper.md
      - Estimate quality: results/estimate-quality.md
      - Leaderboards: results/leaderboards.md
      - Shipped agents: results/agents.md
      - Performance: results/performance.md
      - Reliability: results/reliability.md
  - API reference: api.md

plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            # the docstrings document grouped parameters ("low, high:") and keyword settings passed through
            # **kwargs, and give types in the signature only: not faults of the reference
            docstring_options:
              warn_unknown_params: false
              warn_missing_types: false
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            heading_level: 3
            members_order: source
            show_signature_annotations: false
            separate_signature: true

markdown_extensions:
  - tables
  - admonition
  - toc:
      permalink: true
  - pymdownx.superfences

# strict mode fails on any of these
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
