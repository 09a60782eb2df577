//! Frame conversions between world ENU / body FLU (simulation, policy) and NED / FRD (MAVLink, PX4, ArduPilot, Vicon). The only place in the program that converts frames.
