description: damped pendulum swung to upright, torque input
states: [th, w]
controls: [tau]
parameters: {g: 9.81, l: 1.0, b: 0.2}
dynamics:
  drift: [w, -g/l*sin(th) - b*w]
  inputs:
    tau: [0, 1]
domain:
  box: {th: [-pi, pi], w: [-8, 8]}
  periodic: [th]
target:
  gaussian: {mean: [3.0, 0], cov: [0.05, 0.1]}
horizon: 4.0
dt: 0.02
report: {plot: [th, w]}
