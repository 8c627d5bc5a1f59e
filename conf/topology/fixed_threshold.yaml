# @package experiment.topology
# A fixed T1 length instead of 2 sigma eta dt.
threshold: 0.02
