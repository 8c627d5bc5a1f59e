"""``python -m torchvertex experiment=<name> [overrides]`` (also the ``torchvertex`` command).

See ``docs/running.md`` for the experiments, config groups, launchers and sweeps.
"""

from __future__ import annotations

from pathlib import Path

import hydra
from omegaconf import DictConfig

from .app import run_job
from .config import register_configs

#: The app's configs: ``conf/`` at the top of a source checkout (editable install), else the
#: copy a wheel or non-editable install carries inside the package (``torchvertex/conf``).
_CHECKOUT_CONF = Path(__file__).resolve().parent.parent / "conf"
CONFIG_DIR = str(_CHECKOUT_CONF if (_CHECKOUT_CONF / "config.yaml").is_file()
                 else Path(__file__).resolve().parent / "conf")

register_configs()


@hydra.main(version_base="1.3", config_path=CONFIG_DIR, config_name="config")
def _hydra_main(cfg: DictConfig) -> None:
    run_job(cfg)


def main() -> None:
    """Entry point of the Hydra app (parses ``sys.argv``)."""
    _hydra_main()


if __name__ == "__main__":
    main()
