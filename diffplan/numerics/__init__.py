"""Numerical building blocks shared by the stages: the compiled system, LTI formulas, KDE, distributions, networks, metrics."""
