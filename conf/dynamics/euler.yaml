# @package experiment.dynamics
# Displacement-limited explicit Euler: no vertex moves more than max_step per step.
integrator: euler
