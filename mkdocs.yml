site_name: safefilter
site_description: >-
  Safety filters for unknown nonlinear systems with input constraints: neural integral
  control barrier functions on an explicit QP.
docs_dir: docs
site_dir: out/site
strict: true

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

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: numpy
            show_source: false
            show_root_heading: false
            heading_level: 2
            members_order: source
            show_signature_annotations: false
            separate_signature: true
            merge_init_into_class: true

nav:
  - Home: index.md
  - Design: design.md
  - Results: results.md
  - Findings: findings.md
  - Deployment (C export): deployment.md
  - Measurements:
      - Benchmark, vehicle: benchmark_vehicle.md
      - Benchmark, quadrotor-pendulum: benchmark_quadrotor_pendulum.md
      - QP solver study: solver_study.md
      - Per-call latency: bench.md
      - Scale-out (local processes, Ray): scale-out.md
      - Reliability (statuses, time limits, fuzzing): reliability.md
  - API reference:
      - safefilter: api/safefilter.md
      - safefilter.guards: api/guards.md
      - safefilter.gym: api/gym.md
      - solvers: api/solvers.md
      - verification: api/verification.md
      - learning: api/learning.md
