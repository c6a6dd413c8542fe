"""Offline tuning from flight logs: the cameras' latency (``latency``) and the law's gains (``gains``)."""
