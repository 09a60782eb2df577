//! MAVLink and motion-capture wire formats and connections.
