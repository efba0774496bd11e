description: Predator-prey populations steered by harvesting rates to a coexistence point.
states: [prey, pred]
controls: [h1, h2]
parameters: {a: 1.0, b: 1.0}
dynamics:
  xdot: [prey*(a - pred) - h1*prey, pred*(prey - b) - h2*pred]
domain:
  box: {prey: [0.2, 3], pred: [0.2, 3]}
target:
  gaussian: {mean: [1.2, 0.8], cov: 0.02}
horizon: 5
dt: 0.05
