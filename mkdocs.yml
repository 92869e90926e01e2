site_name: Remote-estimation radio allocator
site_description: DRL radio-resource allocation for wireless remote state estimation
docs_dir: docs
site_dir: site
strict: true
theme:
  name: material
  features: [navigation.sections, content.code.copy]
markdown_extensions:
  - tables
  - toc:
      permalink: true
  - admonition
  - pymdownx.superfences
  - pymdownx.snippets:  # docs/results.md includes the generated tables of results/
      base_path: [.]
      check_paths: true
nav:
  - Home: index.md
  - Design and physics: design.md
  - Architecture: architecture.md
  - Training: training.md
  - Service and deployment: service.md
  - Client and trace: client.md
  - Results: results.md
  - Benchmarks: benchmarks.md
  - Changelog: changelog.md
