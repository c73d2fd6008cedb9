# The user documentation as a site: `make docs` (scripts/docs.sh) builds it with --strict into build/docs/site.
site_name: ehservo
site_description: Position control of a valve-controlled asymmetric hydraulic cylinder
docs_dir: docs
site_dir: build/docs/site
use_directory_urls: false   # the built site opens from the file system too
exclude_docs: |
  requirements.txt
  _ext/

theme:
  name: mkdocs
  navigation_depth: 3

markdown_extensions:
  - toc:
      permalink: true
  - tables
  - fenced_code
  - def_list

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [python]
          options:
            # the docstrings' reStructuredText-like definition lists as Markdown ones (docs/_ext/)
            extensions:
              - docs/_ext/definition_lists.py:DefinitionLists
            docstring_style: null      # the docstrings are free-form prose, not Google/NumPy/Sphinx sections
            show_root_heading: true
            show_root_full_path: true
            show_source: false
            show_submodules: false
            members_order: source
            merge_init_into_class: true
            heading_level: 2

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

nav:
  - Home: index.md
  - Guides:
      - Getting started: guides/getting-started.md
      - Reproduce the paper: guides/reproduce.md
      - Write your own tests: guides/testing.md
      - Commission a cylinder: commissioning.md
      - Deploy on a control PC: guides/deploy.md
      - Run sweeps on a cluster: guides/cluster.md
  - Results:
      - "Cases 1–3": results.md
      - Beyond the paper: studies.md
      - Benchmarks: benchmarks.md
      - Open choices: choices.md
      - The paper profile: calibration/calibration.md
      - Tuning (the 95th percentile, then three tail retunes):
          - "PPNARC (C1)": tuning/case2_C1/summary.md
          - "PPNARC (C1), tail 1": tuning/case2_C1/tail_1/summary.md
          - "PPNARC (C1), tail 2": tuning/case2_C1/tail_2/summary.md
          - "PPNARC (C1), tail 3": tuning/case2_C1/tail_3/summary.md
          - "PPARC (C3)": tuning/case2_C3/summary.md
          - "PPARC (C3), tail 1": tuning/case2_C3/tail_1/summary.md
          - "PPARC (C3), tail 2": tuning/case2_C3/tail_2/summary.md
          - "PPARC (C3), tail 3": tuning/case2_C3/tail_3/summary.md
          - "PID": tuning/case2_PID/summary.md
          - "PID, tail 1": tuning/case2_PID/tail_1/summary.md
          - "PID, tail 2": tuning/case2_PID/tail_2/summary.md
          - "PID, tail 3": tuning/case2_PID/tail_3/summary.md
          - "Which round ships": tuning/validation.md
      - "PPNARC's tail": tail/case2_C1/summary.md
      - "PPNARC's tail, the box wrong": tail/case2_C1_wrong_box/summary.md
  - Design:
      - Architecture: architecture.md
      - Derivation: derivation.md
      - Identification: identification.md
      - The real-time node: realtime.md
      - CAN tests in a VM: vcan-vm.md
  - Python API:
      - Overview: api/index.md
      - Scenarios: api/scenarios.md
      - Metrics, reports, figures: api/metrics.md
      - CAN loop and simulated rig: api/can_loop.md
      - Identification: api/identification.md
      - Commissioning: api/commissioning.md
      - Robustness and tuning: api/robustness.md
      - Studies and calibration: api/studies.md
      - The vcan VM: api/vcan_vm.md
      - Closed-loop tests: api/testing.md
