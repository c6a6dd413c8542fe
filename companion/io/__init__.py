"""Shells' I/O: links, autopilot adapters and camera sources."""
