site_name: flatres
site_description: Learning flatness-preserving residual dynamics for pure-feedback control systems
docs_dir: docs
# `./run docs` builds into site/ (the default site_dir, ignored by git)

theme:
  name: material
  font: false          # no web fonts fetched from the network; the system fonts are used
  features:
    - navigation.sections
    - content.code.copy

nav:
  - Home: index.md
  - The math, mapped to code: math.md
  - Closed-loop control: control.md
  - Writing a system plugin: plugins.md
  - Built-in systems: systems.md
  - Command line: cli.md

plugins:
  - search             # built into mkdocs, runs offline

markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.inlinehilite
  - pymdownx.superfences

validation:
  nav:
    omitted_files: warn
    not_found: warn
  links:
    not_found: warn
    anchors: warn
    unrecognized_links: warn
