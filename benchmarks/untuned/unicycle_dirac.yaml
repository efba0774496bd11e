# Written from docs/problem-format.md on 2026-12-25, no stage option: a unicycle parked at one
# point, heading east (a single Dirac), from anywhere in the box and any heading.
# It misses (0.15% within 0.05, the median distance 0.36), and its miss names the Dirac as a Gaussian of
# std 0.025 with rollout.eps=1e-3: so declared, energy ratio 0.0095, median distance 0.083, but y 23
# times too wide (docs/results.md#diracs-for-a-learned-law-2026-12-25).
states: [x, y, theta]
controls: [v, w]
dynamics:
  inputs:
    v: [cos(theta), sin(theta), 0]
    w: [0, 0, 1]
domain:
  box: {x: [-2, 2], y: [-2, 2], theta: [-pi, pi]}
  periodic: [theta]
target:
  mixture:
    - {weight: 1, mean: [0, 0, 0], cov: 0}
noise: {uniform: {}}
horizon: 5.0
dt: 0.05
