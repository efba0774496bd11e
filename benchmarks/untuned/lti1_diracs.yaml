description: A scalar unstable LTI system onto two points.
states: [x]
controls: [u]
dynamics: {A: [[0.5]], B: [[1]]}
domain: {unbounded: true}
target:
  mixture:
    - {weight: 0.3, mean: [-1], cov: 0}
    - {weight: 0.7, mean: [1.5], cov: 0}
horizon: 4.0
dt: 0.05
