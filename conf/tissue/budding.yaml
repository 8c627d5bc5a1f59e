# @package experiment.tissue
# docs/physics.md §8: a 34-cell patch (radius 3.1 spacings) in a 20 x 23 sheet buds and pinches off.
nx: 20
ny: 23
patch_radius: 3.1
z_noise: 0.1
