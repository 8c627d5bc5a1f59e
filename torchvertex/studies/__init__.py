"""The studies of DESIGN.md §6, one module each, and the registry that names them.

Every study module exposes a frozen dataclass ``Config`` (all fields typed, with
defaults) and ``run(config, out_dir=None, progress=False)`` that runs the whole study,
writes its tables and figures into ``out_dir`` (when given) and returns them.

:data:`STUDIES` maps the experiment names of the Hydra app (``conf/experiment/<name>.yaml``)
to those modules; :func:`load_study` imports one by name.
"""

from __future__ import annotations

import importlib
from types import ModuleType

from ..errors import ConfigError

#: Experiment name -> module implementing it (``Config`` and ``run``).
STUDIES: dict[str, str] = {
    "budding": "torchvertex.studies.budding",
    "cable_buckling": "torchvertex.studies.buckling",
    "stiffness_buckling": "torchvertex.studies.buckling",
    "intercalation": "torchvertex.studies.intercalation",
    "appendage": "torchvertex.studies.appendage",
}


def load_study(name: str) -> ModuleType:
    """Import the module of the study ``name`` (a key of :data:`STUDIES`).

    Raises:
        ConfigError: the name is not registered, or its module lacks ``Config`` or ``run``.
    """
    if name not in STUDIES:
        raise ConfigError(f"unknown study {name!r}; known studies: {sorted(STUDIES)}")
    module = importlib.import_module(STUDIES[name])
    for attr in ("Config", "run"):
        if not hasattr(module, attr):
            raise ConfigError(f"study module {module.__name__} has no {attr!r}")
    return module


__all__ = ["STUDIES", "load_study"]
