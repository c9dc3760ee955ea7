site_name: flatres
site_description: Learning flatness-preserving residual dynamics for pure-feedback control systems
docs_dir: docs
# `./run docs` builds into site/ (the default site_dir, ignored by git)

theme:
  name: material
  font: false          # no web fonts fetched from the network; the system fonts are used
  features:
    - navigation.sections
    - navigation.indexes   # a section's index page is the section's own link (one "API reference", not two)
    - content.code.copy

# the scripts and the example package beside the pages are not pages (the pages include them by snippets)
# and the tables docs/make_results.py copies beside the figures are in docs/results.md already
exclude_docs: |
  *.py
  /examples/
  /results/**/*.md

nav:
  - Home: index.md
  - Tutorials:
      - The Python workflow: tutorials/python-workflow.md
      - Writing a system plugin: plugins.md
      - Training on recorded data: tutorials/recorded-data.md
      - Choosing the controller and NMPC settings: tutorials/tuning.md
  - The math, mapped to code: math.md
  - Closed-loop control: control.md
  - Online adaptation: adaptation.md
  - Planning with a learned model: planning.md
  - Built-in systems: systems.md
  - quad3d on RotorPy: quad3d.md
  - An arm on MuJoCo: mujoco.md
  - Command line: cli.md
  - Results: results.md
  - What flatres refuses, and how: refusals.md
  - Testing your system: testing.md
  - Writing the docs: contributing.md
  - API reference:
      - api/index.md
      - flatres.api: api/api.md
      - flatres.planning: api/planning.md
      - flatres.interop.control: api/interop.control.md
      - flatres.system: api/system.md
      - flatres.residual: api/residual.md
      - flatres.flatmap: api/flatmap.md
      - flatres.regularity: api/regularity.md
      - flatres.reference: api/reference.md
      - flatres.simulate: api/simulate.md
      - flatres.plant: api/plant.md
      - flatres.sampling: api/sampling.md
      - flatres.data: api/data.md
      - flatres.train: api/train.md
      - flatres.checkpoints: api/checkpoints.md
      - flatres.plugins: api/plugins.md
      - flatres.config: api/config.md
      - flatres.resolve: api/resolve.md
      - flatres.errors: api/errors.md
      - flatres.admission: api/admission.md
      - flatres.angles: api/angles.md
      - flatres.files: api/files.md
      - flatres.control.flat: api/control.flat.md
      - flatres.adapt: api/adapt.md
      - flatres.control.nmpc: api/control.nmpc.md
      - flatres.control.linear: api/control.linear.md
      - flatres.experiments.open_loop: api/experiments.open_loop.md
      - flatres.experiments.closed_loop: api/experiments.closed_loop.md

plugins:
  - search             # built into mkdocs, runs offline
  - mkdocstrings:      # the API reference, from the docstrings
      default_handler: python
      handlers:
        python:
          # the package flatres is the folder framework/ (pyproject's package-dir); griffe finds
          # packages by folder name, so docs/.api-src/flatres is a symlink to ../../framework
          # (a dot-folder: mkdocs does not copy it into the site)
          paths: [docs/.api-src]
          options:
            extensions:                 # reST roles, tables, literal blocks and formulas of the docstrings
              - docs/.hooks/rst_docstrings.py:RstDocstrings
            docstring_style: numpy      # Parameters / Returns / Raises sections, rendered as tables
            docstring_section_style: table
            merge_init_into_class: true # a class's signature is its constructor's (a dataclass's fields)
            show_signature: true
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            show_signature_annotations: true
            separate_signature: true
            members_order: source
            filters: ["!^_"]
            heading_level: 2

# Math: pymdownx.arithmatex (generic) leaves \( … \) and \[ … \] in the page and KaTeX
# typesets them in the browser.  KaTeX is shipped in docs/assets/katex (no CDN).
extra_css:
  - assets/katex/katex.min.css
  - stylesheets/extra.css   # 88-column code blocks fit the text column
extra_javascript:
  - assets/katex/katex.min.js
  - assets/katex/contrib/auto-render.min.js
  - javascripts/katex-init.js

markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight:
      pygments_lang_class: true   # language-NAME on every code block (tests/test_docs.py checks them)
  - pymdownx.inlinehilite
  - pymdownx.superfences
  - pymdownx.snippets:       # --8<-- "path": a file of the repository in a page (the plugin tutorial's package)
      base_path: [.]
      check_paths: true      # a missing file fails the build
      dedent_subsections: true   # "FILE:NAME" sections dedented: a method is shown as a function
  - pymdownx.arithmatex:
      generic: true

validation:
  nav:
    omitted_files: warn
    not_found: warn
  links:
    not_found: warn
    anchors: warn
    unrecognized_links: warn
