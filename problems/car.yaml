# A kinematic car (bicycle model) with its steering angle as a state: steer a cloud of cars
# spread over the arena, any heading and any steering angle, to a Gaussian at the origin,
# pointing along x with the wheels straight. No stage option: `auto` picks Algorithm 1
# fine-tuned from a score fit (the lateral direction takes brackets of depth 3) and every size
# is the default's (`diffplan status problems/car.yaml`).
#
# dt is the one thing set by a measurement: at dt = 0.05 the end is too wide in the heading
# (covariance error 0.32 to 0.38 over seeds 0-2, against issue 18's 0.3); at 0.025, 0.16 to 0.29
# on seeds 0-2 and 4, 0.36 on seed 3, which warns (docs/results.md#the-kinematic-car-at-a-finer-dt-2026-12-25).
description: >-
  Kinematic car (x, y, heading theta, steering angle phi; inputs speed v and steering rate w,
  wheelbase L = 0.5, |phi| <= 0.6) carried from uniform noise to N(0, diag(0.2, 0.2, 0.2, 0.02)).

states: [x, y, theta, phi]
controls: [v, w]
parameters: {L: 0.5}

# Driftless: xdot = v (cos theta, sin theta, tan(phi) / L, 0) + w (0, 0, 0, 1).
# [g_w, g_v] = (0, 0, 1 / (L cos^2 phi), 0) turns the car; [g_v, [g_w, g_v]] moves it sideways.
dynamics:
  inputs:
    v: [cos(theta), sin(theta), tan(phi)/L, 0]
    w: [0, 0, 0, 1]

domain:
  box: {x: [-3, 3], y: [-3, 3], theta: [-pi, pi], phi: [-0.6, 0.6]}
  periodic: [theta]

target:
  gaussian: {mean: [0, 0, 0, 0], cov: [0.2, 0.2, 0.2, 0.02]}

horizon: 5.0
dt: 0.025
