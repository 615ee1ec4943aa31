"""Fiducial designs: rods as segments and Plücker lines, built-in designs, checks."""

from ctbot.fiducial.design import Design, Rod, builtin_design, builtin_names, design_from_dict, load_design, plucker

__all__ = ["Design", "Rod", "builtin_design", "builtin_names", "design_from_dict", "load_design", "plucker"]
