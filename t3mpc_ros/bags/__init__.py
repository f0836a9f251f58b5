"""
Bags of a run: topics, QoS, the writer and recovery (the recorder's), the reader and report.

The reader and the report need no rclpy (``report`` runs where rclpy cannot be imported);
the writer and the QoS conversion take rclpy's QoS profiles.
"""
