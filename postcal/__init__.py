"""postcal: post-calibration of independent-model photogrammetric blocks.

Library use mirrors the command line::

    import postcal
    block = postcal.read_block("block.csv")
    config = postcal.read_config("postcal.yaml")
    result = postcal.solve(block, config)                      # rigorous method (default)
    print(postcal.summary(result))                             # the printed summary
    table = postcal.corrected_table(block, result.corrections, result.blunders)
    postcal.write_csv("corrected.csv", table)

    control = postcal.read_control("control.csv", block)
    rigorous = postcal.solve(block, config, method="rigorous", control=control)
    adjusted = postcal.adjust_block(block, control, config)    # independent-model adjustment
    prediction = postcal.predict_block(block, config, control)  # a priori accuracy

The names are exported lazily (PEP 562 module ``__getattr__``): ``import postcal`` loads none of
numpy, scipy or pandas (scipy.stats alone takes 0.7 s), each name's module is imported on first
use.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

__version__ = "0.2.0"

# exported name -> submodule that defines it
_EXPORTS = {
    "Control": "core.block", "adjust_block": "adjustment.plain",
    "Config": "config", "config_from_mapping": "config",
    "corrected_table": "core.correction",
    "BlunderWarning": "errors", "ComputationError": "errors", "CongruencyWarning": "errors",
    "CorrelationWarning": "errors", "DataWarning": "errors", "EstimabilityWarning": "errors",
    "InputError": "errors", "PostcalError": "errors", "PostcalWarning": "errors",
    "solve": "fit.solve",
    "predict_block": "actions.predict",
    "Block": "core.block", "read_block": "io.block", "read_config": "io.configfile",
    "read_control": "io.control", "write_csv": "io.writers", "write_json": "io.writers",
    "AdjustResult": "results.adjust_result", "ParameterResult": "results.records",
    "Solution": "results.solution", "Status": "results.records", "Diagnostic": "results.messages",
    "SolveResult": "results.solve_result", "summary": "report.text",
}

__all__ = ["AdjustResult", "Block", "BlunderWarning", "ComputationError", "Config", "Control",
           "CongruencyWarning", "CorrelationWarning", "DataWarning", "Diagnostic", "EstimabilityWarning",
           "InputError", "ParameterResult", "PostcalError", "PostcalWarning", "Solution",
           "SolveResult", "Status", "adjust_block", "config_from_mapping", "corrected_table", "predict_block",
           "read_block", "read_config", "read_control", "solve", "summary", "write_csv", "write_json"]


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'postcal' has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value  # cache: __getattr__ runs once per name
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))


if TYPE_CHECKING:  # for type checkers and IDEs: the eager imports
    from .actions.predict import predict_block
    from .adjustment.plain import adjust_block
    from .config import Config, config_from_mapping
    from .core.block import Block, Control
    from .core.correction import corrected_table
    from .errors import (
        BlunderWarning,
        ComputationError,
        CongruencyWarning,
        CorrelationWarning,
        DataWarning,
        EstimabilityWarning,
        InputError,
        PostcalError,
        PostcalWarning,
    )
    from .fit.solve import solve
    from .io.block import read_block
    from .io.configfile import read_config
    from .io.control import read_control
    from .io.writers import write_csv, write_json
    from .report.text import summary
    from .results.adjust_result import AdjustResult
    from .results.messages import Diagnostic
    from .results.records import ParameterResult, Status
    from .results.solution import Solution
    from .results.solve_result import SolveResult
