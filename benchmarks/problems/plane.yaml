# The benchmarks' small problem: a fully actuated point on a square, to an off-centre Gaussian.
# benchmarks/sweep.py and benchmarks/data_parallel.py append their own stage options.
states: [x, y]
controls: [ux, uy]
dynamics:
  inputs: {ux: [1, 0], uy: [0, 1]}
domain:
  box: {x: [-1, 1], y: [-1, 1]}
target: {gaussian: {mean: [0.2, 0], cov: 0.05}}
horizon: 2.0
dt: 0.05
