# @package experiment.topology
# Deterministic T1s: threshold 2 sigma eta dt, new edge 2.2 x the old one (docs/physics.md §3).
policy: intercalate
junctions: paper   # the policy above is the paper rule's
