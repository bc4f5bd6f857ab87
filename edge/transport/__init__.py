"""Where poses go: Zenoh messages and sessions, the watcher, ROS 2 over rmw_zenoh, MCAP, the Foxglove view."""
