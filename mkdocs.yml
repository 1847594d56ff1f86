# The user guide: `make docs` builds it (strict) into build/site/, `.venv/bin/mkdocs serve` serves it at
# http://127.0.0.1:8000 with live reload. The home page is README.md and the option reference is generated from
# the tyro configs, both by tools/docs_hooks.py; nothing is downloaded at build time.
site_name: dpr
site_description: Depth-aware pretraining for robots - ScanNet and ManiSkill data to shards, loaders, pretraining and BC.
docs_dir: docs
site_dir: build/site
strict: true

hooks:
  - tools/docs_hooks.py

watch:
  - README.md
  - experts
  - tools/docs_hooks.py
  - dpr_data
  - dpr_models

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
  not_found: warn

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight

markdown_extensions:
  - admonition
  - attr_list
  - md_in_html
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.inlinehilite
  - pymdownx.snippets:
      check_paths: true   # base_path: the repository root, set by tools/docs_hooks.py
  - pymdownx.superfences:
      custom_fences:
        - name: mermaid
          class: mermaid
          format: !!python/name:pymdownx.superfences.fence_code_format

nav:
  - Home: index.md
  - Data:
      - ScanNet to shards: scannet.md
      - ManiSkill demonstrations: demos.md
      - Engines and storage: engines-storage.md
      - Loaders: loaders.md
      - Dataset cards: cards.md
  - Training:
      - Pretraining and baselines: pretraining.md
      - BC and evaluation: bc-evaluation.md
      - RL experts: rl-experts.md
      - The experiment grid: experiment-grid.md
  - Measuring and testing:
      - Benchmarks and GPU checks: benchmarks.md
      - Testing: testing.md
      - Repository layout: layout.md
  - Option reference:
      - dpr-data: reference/dpr-data.md
      - dpr-train: reference/dpr-train.md
  - Roadmap: roadmap.md
  - Notes:
      - StackCube-v1 expert runs: notes/stackcube-runs.md
      - RL runs to continue: notes/rl-runs.md
      - Older measurements: notes/older-measurements.md
