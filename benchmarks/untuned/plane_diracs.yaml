# Written from docs/problem-format.md on 2026-12-25, no stage option: a fully actuated plane
# from anywhere in the box onto two goal points (a Dirac mixture, weights 0.3 / 0.7), with the
# learned score law `auto` picks (not an LTI system, so no closed form).
# Until 2026-12-25 train crashed (a float32 Cholesky of the two-point snapshot); it now runs and
# misses: 0.1% within 0.05 of the Diracs, the median distance 0.32 (0.15 since the tau = 0
# snapshot is left out of the score fit: 2.9% and 6.0% within); the score law does not
# resolve Diracs. Its miss names each as a Gaussian of std 0.025 with rollout.eps=1e-3, which reaches
# energy ratio 0.0075 (docs/results.md#diracs-for-a-learned-law-2026-12-25).
states: [x, y]
controls: [ux, uy]
dynamics:
  inputs:
    ux: [1, 0]
    uy: [0, 1]
domain:
  box: {x: [-2, 2], y: [-2, 2]}
target:
  mixture:
    - {weight: 0.3, mean: [-1, 0], cov: 0}
    - {weight: 0.7, mean: [1, 0.5], cov: 0}
noise: {uniform: {}}
horizon: 3.0
dt: 0.05
