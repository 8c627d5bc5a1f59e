# @package experiment
device: cpu
dtype: float32
