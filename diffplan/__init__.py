"""diffplan: score-matching diffusion feedback control and planning of nonlinear systems."""
__version__ = "0.1.0"
