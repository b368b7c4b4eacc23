"""What travels between processes: MAVLink 2 framing and signing and the project's messages,
PX4 v1.15's uXRCE-DDS types and topic names, the UDP port plan, the simulated Wi-Fi link's
delay and loss model, sender clock offsets and `.tlog` telemetry files. Pure: no sockets.

Bottom layer: imports no other part of `flightstack`.
"""
