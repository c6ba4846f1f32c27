"""ROS 2 in rmw_zenoh's wire format, without ROS: the names and keys (keys.py) and the CDR messages (messages.py).

Nothing here opens a Zenoh session; robotd/daemon/ros2.py publishes on the daemon's one session.
"""
