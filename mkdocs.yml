site_name: pivotctl
site_description: Teach industrial robots in-hand pivoting; PPO in MuJoCo, cross-simulator eval, ruckig-smoothed deploy.
docs_dir: docs
theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight
hooks:
  - docs/hooks/generated_pages.py
exclude_docs: |
  hooks/
markdown_extensions:
  - tables
  - admonition
  - attr_list
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Concepts:
      - The cell: concepts/cell.md
      - The task: concepts/task.md
      - The policy interface: concepts/policy-interface.md
      - Deploying safely: concepts/deploying-safely.md
      - Trust: concepts/trust.md
  - How-to guides:
      - Train for your part: howto/train.md
      - Evaluate across simulators: howto/evaluate.md
      - Rehearse on the emulator: howto/emulator.md
      - Deploy on an ABB cell: howto/abb.md
      - Ray sweeps and tuning: howto/ray.md
      - Recordings: howto/recordings.md
  - Reference:
      - CLI reference: reference/cli.md
      - Commands at a glance: reference/overview.md
  - Benchmarks:
      - Summary: benchmarks/index.md
      - Latest figures: benchmarks/latest.md
  - Research log:
      - research-log/index.md
      - The scripted baseline: research-log/scripted-baseline.md
      - PPO training and drift: research-log/ppo-training.md
      - Cross-simulator gap: research-log/cross-simulator.md
      - Generalization: research-log/generalization.md
      - Model mismatch: research-log/model-mismatch.md
      - Training through the smoother: research-log/smoothing.md
      - The deploy policy: research-log/deploy-policy.md
      - The deploy policy, records: research-log/deploy-policy-records.md
      - Speed and timing: research-log/speed.md
      - The policy interface, before and after: research-log/policy-interface.md
      - Docstrings' figures: research-log/docstrings.md
  - Development: development.md
