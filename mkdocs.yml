# The documentation site: `mkdocs serve` (live, at http://127.0.0.1:8000) or `mkdocs build --strict`
# (into site/), from the root of a checkout with the `docs` extra installed. tests/test_docs_site.py
# builds it strictly and checks it in a headless chromium.
site_name: onnx-surgery
site_description: Neural-network surgery at the ONNX graph level
docs_dir: docs
strict: true
# docs/*.md are the pages; the landing page is README.md itself and the results pages are the
# files the benchmarks and experiments write: scripts/docs_hooks.py adds them, so none is a copy.
hooks:
  - scripts/docs_hooks.py
theme:
  name: material
  font: false          # no Google Fonts: the site works offline (and its browser test has no network)
  features:
    - navigation.sections
    - navigation.top
    - search.highlight
    - content.code.copy
plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: ["."]
          options:
            docstring_style: google
            show_source: false
            show_root_heading: true
            show_root_full_path: false
            heading_level: 3
            members_order: source
            filters: ["!^_"]
            show_signature_annotations: true
            separate_signature: true
markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Concepts: concepts.md
  - How-to:
      - PyTorch: pytorch.md
      - Keras: keras.md
      - Stable-Baselines3: sb3.md
      - Hugging Face: huggingface.md
      - JAX/Flax: jax.md
      - CleanRL: CLEANRL.md
      - RLlib: rllib.md
      - Transformers and --init clone: transformers.md
      - Continuing to train: continue-training.md
  - Reference:
      - Command line: commands.md
      - Python API: api.md
      - Limits: limits.md
      - Threat model: THREAT_MODEL.md
      - Where the code lives: code.md
  - Benchmarks and experiments:
      - Overview: results.md
      - Scale benchmarks: benchmarks/RESULTS.md
      - Model zoos: benchmarks/ZOO.md
      - Experiments: experiments/RESULTS.md
