"""Fiducial designs: rods as segments and Plücker lines, built-in designs, checks."""

from ctbot.fiducial.design import DEFAULT_DESIGN, Design, Rod, builtin_design, builtin_names, design_from_dict, load_design, plucker

__all__ = ["DEFAULT_DESIGN", "Design", "Rod", "builtin_design", "builtin_names", "design_from_dict", "load_design", "plucker"]
