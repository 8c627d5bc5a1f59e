"""The studies of docs/physics.md §6, one module each, and the registry that names them.

Every study module exposes a frozen dataclass ``Config`` (all fields typed, with
defaults) and ``run(config, out_dir=None, progress=False)`` that runs the whole study,
writes its tables and figures into ``out_dir`` (when given) and returns them.

:data:`STUDIES` maps the experiment names of the Hydra app (``conf/experiment/<name>.yaml``)
to those modules; :func:`load_study` imports one by name.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import Any

from ..errors import ConfigError


@dataclass(frozen=True)
class Study:
    """Where a study lives: its module and the names of its config class and run function."""

    module: str
    config: str = "Config"
    run: str = "run"


@dataclass(frozen=True)
class LoadedStudy:
    """An imported study: ``Config`` (the frozen config dataclass) and ``run(config, out_dir, progress)``."""

    name: str
    module: str
    Config: type
    run: Any


#: Experiment name -> where its ``Config`` and ``run`` live.
STUDIES: dict[str, Study] = {
    "budding": Study("torchvertex.studies.budding"),
    "cable_buckling": Study("torchvertex.studies.buckling", "CableConfig", "run_cable"),
    "stiffness_buckling": Study("torchvertex.studies.buckling", "StiffnessConfig", "run_stiffness"),
    "intercalation": Study("torchvertex.studies.intercalation"),
    "appendage": Study("torchvertex.studies.appendage"),
    "growth": Study("torchvertex.studies.growth"),
}

#: Experiment configs that are presets of a study (``conf/experiment/<preset>.yaml`` sets
#: that study's fields): preset name -> study name.
PRESETS: dict[str, str] = {"pinchoff": "budding"}


def load_study(name: str) -> LoadedStudy:
    """Import the study ``name`` (a key of :data:`STUDIES`).

    Raises:
        ConfigError: the name is not registered, or its module lacks the config class or
            the run function.
    """
    if name not in STUDIES:
        raise ConfigError(f"unknown study {name!r}; known studies: {sorted(STUDIES)}")
    entry = STUDIES[name]
    module = importlib.import_module(entry.module)
    for attr in (entry.config, entry.run):
        if not hasattr(module, attr):
            raise ConfigError(f"study module {module.__name__} has no {attr!r}")
    return LoadedStudy(name, entry.module, getattr(module, entry.config), getattr(module, entry.run))


__all__ = ["PRESETS", "STUDIES", "LoadedStudy", "Study", "load_study"]
