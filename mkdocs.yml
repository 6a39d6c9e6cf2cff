site_name: IPE, Interactive Parallel Exploration as a distributed system
site_description: N off-policy learners, one shared replay buffer and a chief that guides them, over Eclipse Zenoh
docs_dir: docs
site_dir: site
theme:
  name: material
  features:
    - navigation.sections
    - search.highlight
    - content.code.copy
exclude_docs: |
  gen_pages.py
plugins:
  - search
  - gen-files:
      scripts:
        - docs/gen_pages.py
markdown_extensions:
  - tables
  - admonition
  - toc:
      permalink: true
  - pymdownx.superfences
# --strict turns every warning into a failure: a link to a page or an anchor that is not there fails the build.
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
nav:
  - Home: index.md
  - Set-up and a first run: getting-started.md
  - Configuration and presets: configuration.md
  - Every flag: reference/config.md
  - What a run leaves behind: run-folder.md
  - Algorithms and methods: algorithms.md
  - Across machines: machines.md
  - Slurm: slurm.md
  - Security: security.md
  - Faults and resuming: faults.md
  - Experiments and statistics: experiments.md
  - Speed: speed.md
  - The protocol, for third parties: protocol.md
  - Design, for contributors: design.md
