# @package experiment.tissue
# A quick sheet: 12 x 13 hexagons, patch of radius 2.1 spacings (14 cells).
nx: 12
ny: 13
patch_radius: 2.1
