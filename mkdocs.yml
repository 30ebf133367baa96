site_name: resotherm
site_description: Exhaust (turbine-inlet) temperature from in-cylinder pressure resonance, over test-cell MCAP recordings
docs_dir: docs
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
nav:
  - Home: index.md
  - The method and its equations: method.md
  - 'The mode family: which line is the (1,0)': mode-family.md
  - 'The gas, not the thermocouple: the probe model': probe.md
  - The simulator: simulator.md
  - pipeline.yaml and the stages: pipeline.md
  - Outputs: outputs.md
  - Calibration: calibration.md
  - Nightly operation and Dask: operation.md
  - Recordings and ingest: ingest.md
  - Scale and reliability: reliability.md
  - Benchmarks: benchmarks.md
  - Troubleshooting: troubleshooting.md
  - 'Contract: the recording format': contracts/recording-format.md
  - 'Contract: the output format': contracts/output-format.md
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
