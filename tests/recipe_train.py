"""``recipes/train.py`` imported in this process: a composed config trained without a subprocess.

A subprocess costs seconds of imports per run; these helpers let a test train many short runs
(every preset pair) in one process, through the recipe's own ``train`` function.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path
from types import ModuleType
from typing import Any

from hydra import compose, initialize_config_dir
from omegaconf import DictConfig

ROOT = Path(__file__).resolve().parents[1]
CONF = ROOT / "conf"


def load_recipe() -> ModuleType:
    """The module ``recipes/train.py`` (imported once; it registers its OmegaConf resolvers)."""
    import sys

    if "torchrl_sd_train_recipe" in sys.modules:
        return sys.modules["torchrl_sd_train_recipe"]
    spec = importlib.util.spec_from_file_location(
        "torchrl_sd_train_recipe", ROOT / "recipes" / "train.py"
    )
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def presets(group: str) -> list[str]:
    """The options of a config group, from the files in ``conf/<group>/``."""
    return sorted(path.stem for path in (CONF / group).glob("*.yaml"))


def compose_config(*overrides: str) -> DictConfig:
    """The recipe's configuration with ``overrides``, as Hydra composes it for a run."""
    load_recipe()
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        return compose(config_name="config", overrides=list(overrides))


def train_in_process(cfg: DictConfig, run_dir: Path) -> dict[str, Any]:
    """Validate ``cfg`` as the recipe does, then train it in ``run_dir``."""
    recipe = load_recipe()
    recipe.validate_config(cfg)
    run_dir.mkdir(parents=True, exist_ok=True)
    return recipe.train(cfg, run_dir)
