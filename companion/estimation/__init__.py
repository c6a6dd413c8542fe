"""State estimation: the error-state EKF (filterpy) and the timestamped state history."""

from companion.estimation.ekf import (
    Channel,
    ChannelCounts,
    Ekf,
    EkfConfig,
    EkfCounters,
    EkfState,
    ImuNoiseMode,
    Outcome,
    attitude_from_gravity,
)
from companion.estimation.imu_noise import ImuNoise, ImuNoiseEstimator
from companion.estimation.state_history import (
    HistoryState,
    OutsideHistoryError,
    StateHistory,
    exposure_time_s,
)

__all__ = [
    "Channel",
    "ChannelCounts",
    "Ekf",
    "EkfConfig",
    "EkfCounters",
    "EkfState",
    "HistoryState",
    "ImuNoise",
    "ImuNoiseEstimator",
    "ImuNoiseMode",
    "Outcome",
    "OutsideHistoryError",
    "StateHistory",
    "attitude_from_gravity",
    "exposure_time_s",
]
