"""Deprecated: the identification fit moved to :mod:`diffwmr.identify.fitting`,
beside the model it fits. Its names still work here, with a DeprecationWarning, for one release."""

from diffwmr._deprecated import moved

__getattr__ = moved(__name__, {}, rest="diffwmr.identify.fitting")
