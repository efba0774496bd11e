# Written from docs/problem-format.md on 2026-12-25, no stage option: Brockett's nonholonomic
# integrator onto two Gaussians stacked along z, the direction only the bracket [g_u, g_v] moves.
# It misses on the energy ratio (0.148; within the components z is 4 times too wide, the split
# is right; docs/results.md#diracs-for-a-learned-law-2026-12-25).
states: [x, y, z]
controls: [u, v]
dynamics:
  inputs:
    u: [1, 0, -y]
    v: [0, 1, x]
domain:
  box: {x: [-2, 2], y: [-2, 2], z: [-2, 2]}
target:
  mixture:
    - {weight: 0.5, mean: [0, 0, -1], cov: 0.05}
    - {weight: 0.5, mean: [0, 0, 1], cov: 0.05}
noise: {uniform: {}}
horizon: 5.0
dt: 0.05
