# @package experiment.tissue
# The smallest sheet that still buds (for tests): seconds per job.
nx: 10
ny: 11
patch_radius: 2.1
