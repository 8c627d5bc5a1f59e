# @package experiment.topology
# Noisy resolution of stubborn junctions (breaks T1 storms on the cable; docs/physics.md §3, §8).
policy: stochastic
junctions: paper   # the policy above is the paper rule's
