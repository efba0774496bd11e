description: Planar quadrotor (thrust and torque, gravity), to hover at the origin.
states: [x, z, th, vx, vz, w]
controls: [f, tau]
parameters: {g: 9.81}
dynamics:
  drift: [vx, vz, w, 0, -g, 0]
  inputs:
    f: [0, 0, 0, -sin(th), cos(th), 0]
    tau: [0, 0, 0, 0, 0, 1]
domain: {unbounded: true}
target:
  gaussian: {mean: [0, 0, 0, 0, 0, 0], cov: 0.05}
horizon: 2.0
dt: 0.02
