"""The motion-capture bridge: a lab's motion-capture system to the leader as signed ODOMETRY."""
