"""Deprecated: reading logged runs moved to :mod:`diffwmr.identify.logs`, beside the model it fits.
Its names still work here, with a DeprecationWarning, for one release."""

from diffwmr._deprecated import moved

__getattr__ = moved(__name__, {}, rest="diffwmr.identify.logs")
