# The API reference, built from the docstrings: `make docs` (and `make test`, with --strict,
# so that a broken reference or docstring fails).
site_name: posekit
site_description: Camera pose from AprilTag and ArUco markers
docs_dir: docs
site_dir: build/site
strict: true
nav:
  - Home: index.md
  - Conventions: conventions.md
  - Calibration files: cameras.md
  - Layouts: layouts.md
  - Output formats: output.md
  - Dask clusters: scale.md
  - API reference:
      - posekit: api/posekit.md
      - Detection backends: api/backends.md
      - Batches and engines: api/batch.md
      - data_synth: api/data_synth.md
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: ["."]
          options:
            docstring_style: numpy
            show_source: false
            show_root_heading: true
            members_order: source
            filters: ["!^_"]
            show_signature_annotations: true
            separate_signature: true
