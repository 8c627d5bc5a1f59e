# @package experiment.topology
# Short edges collapse into 4-fold vertices and rosettes; no T1 resolution.
policy: merge
junctions: paper   # the policy above is the paper rule's
