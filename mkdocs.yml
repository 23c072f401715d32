# The beta-rl documentation site: `make docs` builds it into build/site with --strict.
site_name: beta-rl
site_description: The Beta policy for bounded continuous control, as a first-class TorchRL policy.
docs_dir: docs
site_dir: build/site   # build/ is gitignored
strict: true
use_directory_urls: false   # the built pages open from disk too

theme:
  name: material
  font: false               # no web fonts: the site loads nothing from outside
  features:
    - navigation.sections
    - navigation.indexes
    - content.code.copy
  palette:
    scheme: default

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.details
  - pymdownx.snippets:
      # docs/results/*.md, benchmarks/RESULTS.md and CHANGELOG.md go into the pages as they are
      base_path: [docs, .]
      check_paths: true

hooks:
  - docs/_hooks/conf_reference.py

plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            docstring_options:
              # the docstrings name grouped arguments ("low, high:") and rely on the signature's
              # annotations for types
              warn_unknown_params: false
              warn_missing_types: false
            show_source: false
            show_root_heading: true
            show_root_full_path: false
            members_order: source
            filters: ["!^_"]
            heading_level: 2
            merge_init_into_class: true
            show_signature_annotations: true
            separate_signature: true

validation:
  links:
    anchors: warn        # a link to a missing heading fails the strict build too
    unrecognized_links: warn
  omitted_files: warn

exclude_docs: |
  _hooks/

not_in_nav: |
  results/*.md

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Tutorials:
      - A Beta policy in your own PPO loop: tutorials/ppo-loop.md
      - A sweep and its report: tutorials/sweep-and-report.md
      - Sweeps on SLURM: tutorials/slurm.md
      - The ATV task from SB3 or any gymnasium agent: tutorials/atv-gymnasium.md
  - Concepts:
      - Distributions and the clipping bias: concepts/distributions.md
      - The algorithms: concepts/algorithms.md
      - The off-road ATV task: concepts/atv.md
  - Configuration reference: configuration.md
  - API reference:
      - api/index.md
      - beta_rl.distributions: api/distributions.md
      - beta_rl.policies: api/policies.md
      - beta_rl.models: api/models.md
      - beta_rl.objectives: api/objectives.md
      - beta_rl.envs: api/envs.md
      - beta_rl.trainers: api/trainers.md
      - beta_rl.report and analysis: api/report.md
  - Results:
      - results-pages/index.md
      - "Figure 3.1 and 3.3: the clipping bias": results-pages/fig3.md
      - "Figure 4.1: actor-critic": results-pages/fig4_1.md
      - "Figure 4.2: TRPO": results-pages/fig4_2_trpo.md
      - "Figure 4.2: ACER": results-pages/fig4_2_acer.md
      - "Figure 4.3: ACER on the ATV task": results-pages/fig4_3.md
      - "PPO": results-pages/ppo.md
  - Benchmarks: benchmarks.md
  - Changelog: changelog.md

extra:
  generator: false   # no "Made with" footer link: no page links outside the repository

extra_css:
  - stylesheets/extra.css
