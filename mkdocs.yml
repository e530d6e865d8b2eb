site_name: scara-fault
site_description: A fault-tolerant-control RL environment on a Rust kernel
docs_dir: docs
site_dir: site
strict: true
theme:
  name: material
  features: [navigation.sections, content.code.copy]
nav:
  - Home: index.md
  - Getting started:
      - Install: install.md
      - Quickstart: quickstart.md
      - "Tutorial: PPO vs the classical FTC": tutorial.md
  - The environment: env.md
  - Theory:
      - Model and derivations: theory.md
      - The paper's scenario: paper.md
      - Fault diagnosis: diagnosis.md
  - Benchmark:
      - Protocol: benchmark.md
      - Results: results.md
      - RL agents: rl.md
  - Fault studies: studies.md
  - Vector env and speed: performance.md
  - Security: security.md
  - Reference:
      - Python API: reference/python.md
      - Command line: reference/cli.md
  - Project:
      - Layout: development.md
      - Changelog: changelog.md
      - Citation: citation.md
extra_css:
  - stylesheets/math.css
hooks:
  - docs/hooks.py
markdown_extensions:
  - tables
  - admonition
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
  # $...$ and $$...$$; docs/hooks.py turns them into MathML at build time (no JavaScript).
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [python]
          options:
            docstring_style: null
            # The env docstring is completed at import (its tables come from the kernel):
            # document the live objects, not the source text.
            force_inspection: true
            show_source: false
            show_root_heading: true
            show_signature_annotations: true
            separate_signature: true
            members_order: source
            filters: ["!^_"]
            extensions: [docs/griffe_ext.py:DropBuiltinDocstrings]
exclude_docs: |
  hooks.py
  griffe_ext.py
  results/summary.md
