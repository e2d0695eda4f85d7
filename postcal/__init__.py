"""postcal: post-calibration of independent-model photogrammetric blocks.

Library use mirrors the command line::

    import postcal
    block = postcal.read_block("block.csv")
    config = postcal.read_config("postcal.yaml")
    result = postcal.solve(block, config)                      # the paper's direct method
    print(result.summary())
    postcal.write_csv("corrected.csv", postcal.corrected_table(block, result.corrections))

    control = postcal.read_control("control.csv", block)
    rigorous = postcal.solve(block, config, method="rigorous", control=control)
    adjusted = postcal.adjust_block(block, control, config)    # independent-model adjustment
    prediction = postcal.predict_block(block, config, control)  # a priori accuracy
"""

from .adjustment import Control, adjust_block
from .config import Config, config_from_mapping
from .correction import corrected_table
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
from .pipeline import solve
from .prediction import predict_block
from .reading import Block, read_block, read_config, read_control, write_csv, write_json
from .results import AdjustResult, ParameterResult, Solution, SolveResult

__version__ = "0.2.0"

__all__ = ["AdjustResult", "Block", "BlunderWarning", "ComputationError", "Config", "Control",
           "CongruencyWarning", "CorrelationWarning", "DataWarning", "EstimabilityWarning",
           "InputError", "ParameterResult", "PostcalError", "PostcalWarning", "Solution",
           "SolveResult", "adjust_block", "config_from_mapping", "corrected_table", "predict_block",
           "read_block", "read_config", "read_control", "solve", "write_csv", "write_json"]
