# @package experiment.tissue
# The smallest sheet that still buds and pinches off (tests, quick sweeps): 10 x 11
# hexagons, a 14-cell patch, and a large initial z-noise so that the patch leaves the
# plane before the cable crushes it in the plane.
nx: 10
ny: 11
patch_radius: 2.1
z_noise: 0.3
