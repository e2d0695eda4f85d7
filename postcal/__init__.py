"""postcal: post-calibration of independent-model photogrammetric blocks.

Library use mirrors the command line::

    import postcal
    block = postcal.read_block("block.csv")
    config = postcal.read_config("postcal.yaml")
    result = postcal.solve(block, config)
    print(result.summary())
    postcal.write_csv("corrected.csv", postcal.corrected_table(block, result.corrections))
"""

from .config import Config, config_from_mapping
from .correction import corrected_table
from .errors import (
                     ComputationError,
                     CongruencyWarning,
                     DataWarning,
                     EstimabilityWarning,
                     InputError,
                     PostcalError,
                     PostcalWarning,
)
from .pipeline import solve
from .reading import Block, read_block, read_config, write_csv, write_json
from .results import ParameterResult, Solution, SolveResult

__version__ = "0.1.0"

__all__ = ["Block", "ComputationError", "Config", "CongruencyWarning", "DataWarning",
           "EstimabilityWarning", "InputError", "ParameterResult", "PostcalError",
           "PostcalWarning", "Solution", "SolveResult", "config_from_mapping", "corrected_table",
           "read_block", "read_config", "solve", "write_csv", "write_json"]
