# The guide as a site: .venv/bin/mkdocs serve (http://127.0.0.1:8000), or mkdocs build
# --strict (tests/test_docs.py). The home page is README.md itself (docs/hooks/).
site_name: forcerig
site_description: Wen & Murphy (1991) position/force control as a distributed rig
docs_dir: docs
site_dir: site
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
hooks:
  - docs/hooks/readme_home.py
exclude_docs: |
  hooks/
markdown_extensions:
  - tables
  - toc:
      permalink: true
  - admonition
  - pymdownx.superfences
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
nav:
  - Home: index.md
  - Run and impair: run-and-impair.md
  - The paper, row by row: paper.md
  - CAN and SocketCAN: can.md
  - Foxglove and live views: live.md
  - ROS 2 bags: ros2.md
  - Hosts and clusters: hosts.md
  - Realtime figures: realtime.md
  - Writing a law: writing-a-law.md
  - Your own arm: your-own-arm.md
  - A node of your own: wire.md
  - Tests: tests.md
  - Scenario reference: scenario-reference.md
