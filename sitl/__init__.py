"""A lightweight physics SITL: vehicle, emulated autopilot on MAVLink, textured world, cameras."""
