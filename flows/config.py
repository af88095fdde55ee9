"""Where the Hydra configs live, the resolvers they use, and ``compose`` for tests and notebooks."""

from __future__ import annotations

import os
from typing import Sequence

from omegaconf import DictConfig, OmegaConf

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CONF_DIR = os.path.join(ROOT, "conf")

# ${semrecon_root:} = the project folder, so artifacts/ and outputs/ do not depend on the cwd.
OmegaConf.register_new_resolver("semrecon_root", lambda: ROOT, replace=True)



def compose(overrides: Sequence[str] = (), config_name: str = "config") -> DictConfig:
    """The config ``semrecon run`` would see with these overrides (without Hydra's run folder)."""
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir

    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        return hydra_compose(config_name=config_name, overrides=list(overrides))
