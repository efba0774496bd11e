"""Stage `forward`: the forward diffusion from the target, its recorded marginals."""
