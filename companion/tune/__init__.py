"""Offline tuning from flight logs: the cameras' latency (``latency``).

The gain search flies the SITL, so it lives there (``sitl.gains``, run as ``companion tune gains``).
"""
