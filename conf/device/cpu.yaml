# @package experiment
device: cpu
dtype: float64
