"""ROS: bags, rmw_zenoh keys and live detections, nav2 masks and costmaps."""
