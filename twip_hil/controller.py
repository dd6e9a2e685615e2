"""The Python API's import path for the controllers
(``from twip_hil.controller import HInfWeights, HInfController``); the code lives in
:mod:`twip_hil.control.controller`."""

from twip_hil.control.controller import HInfController, HInfWeights, LqrController

__all__ = ["HInfController", "HInfWeights", "LqrController"]
