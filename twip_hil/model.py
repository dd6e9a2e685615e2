"""The Python API's import path for the model (``from twip_hil.model import TwipParams``);
the code lives in :mod:`twip_hil.control.model`."""

from twip_hil.control.model import State, TwipParams, rk4_step, saturate

__all__ = ["State", "TwipParams", "rk4_step", "saturate"]
