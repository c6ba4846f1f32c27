"""The estimator: floor flow, wheel and (later) gyro turned into a pose. Pure: no hardware, threads or network.

`odometry.Odometry` is the one object everyone drives. This package imports nothing heavy on its own, so that
`robotd.estimator.params` (what the config shares) loads without OpenCV.
"""
