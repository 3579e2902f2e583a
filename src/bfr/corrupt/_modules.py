"""Imports every module that registers corruptions; add a line per new module."""
