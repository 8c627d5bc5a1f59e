"""The studies of DESIGN.md §6, one module each.

Every study module exposes a frozen dataclass ``Config`` (all fields typed, with
defaults) and ``run(config, out_dir=None, progress=False)`` that runs the whole study,
writes its tables and figures into ``out_dir`` (when given) and returns them.
"""
