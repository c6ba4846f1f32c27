"""robotd: optical-flow odometry for a ground robot with a downward-looking IR camera."""

__version__ = "0.1.0"
