"""Bags of a run without rclpy: the reader and the report (the recorder node writes them)."""
