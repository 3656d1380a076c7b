"""Identification checks on a robot written independently of the library (NumPy alone)."""
