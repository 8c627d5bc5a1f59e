# @package experiment.dynamics
# Embedded Heun-Euler pair with error control (docs/physics.md §2).
integrator: heun
atol: 1.0e-4
