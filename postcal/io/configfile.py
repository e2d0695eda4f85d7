"""The configuration file: :func:`read_config` reads postcal.yaml onto a :class:`~postcal.config.Config`,
:func:`read_yaml` any YAML input (the strict loader of :mod:`postcal.io.yamlsafe`).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from ..config import Config, config_from_mapping
from ..errors import InputError
from .inputcheck import not_a_file
from .yamlsafe import load_yaml, source_name

__all__ = ["read_config", "read_yaml"]


def read_yaml(path: str | os.PathLike[str]) -> Any:
    """The content of a YAML file; InputError if it is missing or not YAML.

    The strict loader (:mod:`postcal.io.yamlsafe`): no aliases, YAML 1.2 numbers, unique keys.
    """
    return load_yaml(path)


def read_config(path: str | os.PathLike[str] | None, base: Config | None = None) -> Config:
    """Read a postcal.yaml file and overlay it on ``base`` (default: the defaults)."""
    if path is None:
        return base or Config()
    if not Path(path).is_file():
        raise InputError(not_a_file(path, "configuration file"))
    return config_from_mapping(read_yaml(path), base=base, source=source_name(path))
