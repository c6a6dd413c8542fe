"""The flight companion: terrain following by average optical flow (Hérissé et al.)."""

__version__ = "0.1.0"
