"""Positions out to autopilots and ground stations: NMEA 0183 over TCP and MAVLink GPS_INPUT
(docs/AUTOPILOT.md).

    position.py   what is published: one frame's smoothed position, its accuracy, its quality
    nmea.py       pure NMEA 0183 sentences (GGA, RMC, VTG, GST) of a position
    nmea_server.py  the TCP server the sentences go out on (bounded per-client queues)
    mavlink.py    GPS_INPUT fields of a position, and the sender (with a 1 Hz HEARTBEAT)
    publisher.py  the thread following the store's events and feeding both
"""
