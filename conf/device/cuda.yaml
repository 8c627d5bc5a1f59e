# @package experiment
device: cuda
dtype: float64
