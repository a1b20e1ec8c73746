"""MCAP bags in the rosbag2 ``ros2`` profile: schemas, writer, reader, recover, and the
record and play nodes."""
