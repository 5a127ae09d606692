site_name: helmsman
site_description: Reinforcement learning for continuous actions, with exact policy distributions.
docs_dir: docs
# the generator and its hooks live beside the pages but are not pages
exclude_docs: |
  _gen/
hooks:
  - docs/_gen/hooks.py
theme:
  name: material
  features:
    - navigation.sections
    - navigation.indexes
    - content.code.copy
    - search.suggest
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.details
  - pymdownx.arithmatex:
      generic: true
plugins:
  - search
  - autorefs
  - mkdocstrings:
      handlers:
        python:
          paths: [src]
          options:
            docstring_style: sphinx
            extensions:
              - docs/_gen/griffe_rest.py:RestRoles
            show_source: false
            show_root_heading: true
            members_order: source
            merge_init_into_class: true
            show_signature_annotations: true
            separate_signature: true
validation:
  nav:
    omitted_files: warn
    not_found: warn
  links:
    not_found: warn
    unrecognized_links: warn
    anchors: warn
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Concepts: concepts.md
  - Commands at a glance: commands.md
  - How-to guides:
      - Your own environment: howto/custom-env.md
      - Goal tasks and HER: howto/her.md
      - Smooth control: howto/smooth-control.md
      - Export and deploy: howto/export.md
      - Resume a run: howto/resume.md
      - Checkpoints: howto/checkpoints.md
      - Callbacks: howto/callbacks.md
      - Schedules and n-step returns: howto/schedules-and-nstep.md
      - Check an environment: howto/check-env.md
      - Networks: howto/networks.md
      - Pixel observations: howto/pixels.md
      - Recurrent policies: howto/recurrent.md
      - Videos: howto/video.md
      - Compare runs: howto/compare-runs.md
      - Tune settings: howto/tuning.md
      - Sweeps on a Ray cluster: howto/sweeps.md
      - Trackers (W&B, MLflow): howto/trackers.md
      - Speed: howto/speed.md
      - Compile auto and its caches: howto/speed-compile.md
      - Troubleshooting: howto/troubleshooting.md
  - Algorithms: algorithms/index.md
  - CLI reference: cli.md
  - API reference:
      - helmsman (train, load, Run): reference/api.md
      - Distributions: reference/distributions.md
      - Registry: reference/registry.md
      - Callbacks and the session: reference/lifecycle.md
      - Action filters: reference/filters.md
      - Errors: reference/errors.md
  - What is trusted: trust.md
  - Benchmarks:
      - benchmarks/index.md
      - The log of every measurement: benchmarks/results.md
  - Releases: releases.md
