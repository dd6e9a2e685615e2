"""twip-hil: run the Raffo et al. (2015) nonlinear H-infinity controller, or your own, against
a two-wheeled self-balancing robot's serial devices, real or emulated, and log every run to MCAP.

The public API, imported on first use (so that the command line starts without numpy's or
mcap's import cost)::

    from twip_hil import Controller, TwipParams, HInfController, HInfWeights, LqrController
    from twip_hil import open_log
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from twip_hil.errors import RunFault, TwipHilError, UsageError

__version__ = "0.1.0"

_EXPORTS = {
    "Controller": "twip_hil.control.controller",
    "HInfController": "twip_hil.control.controller",
    "HInfWeights": "twip_hil.control.controller",
    "LqrController": "twip_hil.control.controller",
    "TwipParams": "twip_hil.control.model",
    "LogFile": "twip_hil.record.logfile",
    "open_log": "twip_hil.record.logfile",
}

__all__ = [
    "Controller",
    "HInfController",
    "HInfWeights",
    "LogFile",
    "LqrController",
    "RunFault",
    "TwipHilError",
    "TwipParams",
    "UsageError",
    "__version__",
    "open_log",
]

if TYPE_CHECKING:
    from twip_hil.control.controller import (
        Controller,
        HInfController,
        HInfWeights,
        LqrController,
    )
    from twip_hil.control.model import TwipParams
    from twip_hil.record.logfile import LogFile, open_log


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'twip_hil' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value
