# @package experiment.topology
# Every short edge merges; many-fold vertices split by force when the split holds (docs/physics.md §3.7).
junctions: resolve
