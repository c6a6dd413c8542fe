"""The fault specs and their transforms: each does what it says, and bad specs say what is wrong."""

from __future__ import annotations

import math
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import yaml

from companion.errors import ConfigError
from companion.measurements import BaroSample, Frame, ImuSample
from sitl.faults import (
    BaroStep,
    CameraDropout,
    Channel,
    FaultSet,
    FrozenFrames,
    ImuDropout,
    ImuSpikes,
    LatencySpike,
    LinkLoss,
    PacketDuplication,
    PacketFaults,
    PacketLoss,
    PacketReorder,
    SaturatedFrames,
    Sensor,
    TexturelessPatch,
    TimestampJump,
    WindGust,
    WrongHoverThrottle,
    black,
    textureless,
    textureless_patch,
)
from sitl.scenario import load_scenario, scenario_from_dict

SCENARIOS = Path(__file__).resolve().parents[2] / "configs" / "scenarios"


def frame(camera: int, seq: int, t_s: float, seed: int = 0) -> Frame:
    image = np.random.default_rng(seed + seq).integers(0, 256, (12, 16), dtype=np.uint8)
    return Frame(camera, t_s, image, seq)


def test_that_a_fault_acts_from_its_start_for_its_duration_or_for_ever() -> None:
    f = CameraDropout(start_s=2.0, duration_s=0.5)
    assert [f.active(t) for t in (1.99, 2.0, 2.49, 2.5)] == [False, True, True, False]
    forever = CameraDropout(start_s=2.0, duration_s=None)
    assert forever.active(1e6) and forever.end_s == math.inf


def test_that_frozen_frames_repeat_the_exact_pixels_with_new_stamps() -> None:
    faults = FaultSet([FrozenFrames(start_s=1.0, duration_s=1.0, camera=0)], seed=1)
    before = faults.frames.apply(frame(0, 0, 0.96), 0.96)
    assert before is not None
    later = [faults.frames.apply(frame(0, k, 1.0 + 0.04 * k), 1.0 + 0.04 * k) for k in range(1, 5)]
    for k, f in enumerate(later, start=1):
        assert f is not None
        assert np.array_equal(f.image, before.image)
        assert f.t_stamp_s == pytest.approx(1.0 + 0.04 * k) and f.seq == k
    other = frame(1, 3, 1.2)
    assert faults.frames.apply(other, 1.2) is other  # camera 1 is not frozen
    after = frame(0, 30, 2.2)
    assert faults.frames.apply(after, 2.2) is after


def test_that_image_faults_remove_the_texture() -> None:
    img = frame(0, 0, 0.0).image
    assert not black(img).any()
    assert np.ptp(textureless(img)) == 0
    patched = textureless_patch(img, 0.5)
    assert np.ptp(patched[3:9, 4:12]) == 0  # the centred 6 × 8 rectangle is flat
    assert np.array_equal(patched[:3], img[:3]) and np.array_equal(patched[:, :4], img[:, :4])
    faults = FaultSet([SaturatedFrames(start_s=0.0, duration_s=1.0), TexturelessPatch(start_s=5.0)], seed=0)
    out = faults.frames.apply(frame(0, 1, 0.5), 0.5)
    assert out is not None and (out.image == 255).all()


def test_that_a_dropout_loses_the_frames_of_its_camera_only() -> None:
    faults = FaultSet([CameraDropout(start_s=1.0, duration_s=1.0, camera=1)], seed=0)
    assert faults.frames.dropped(1, 1.5) and not faults.frames.dropped(0, 1.5)
    assert faults.frames.apply(frame(1, 0, 1.5), 1.5) is None
    assert faults.frames.apply(frame(0, 0, 1.5), 1.5) is not None


def test_that_a_timestamp_jump_shifts_the_stamps_while_it_lasts() -> None:
    faults = FaultSet(
        [
            TimestampJump(start_s=1.0, duration_s=1.0, sensor=Sensor.CAMERA, jump_s=0.5),
            TimestampJump(start_s=1.0, duration_s=1.0, sensor=Sensor.IMU, jump_s=-0.2),
        ],
        seed=0,
    )
    f = faults.frames.apply(frame(0, 0, 1.5), 1.5)
    assert f is not None and f.t_stamp_s == pytest.approx(2.0)
    s = ImuSample(1.5, np.zeros(3), np.zeros(3))
    out = faults.samples.imu(s, 1.5)
    assert out is not None and out.t_s == pytest.approx(1.3)
    assert faults.samples.imu(s, 2.5) is s


def test_that_imu_faults_drop_or_spike_the_samples() -> None:
    s = ImuSample(0.0, np.zeros(3), np.array([0.0, 0.0, -9.81]))
    dropout = FaultSet([ImuDropout(start_s=1.0, duration_s=0.5)], seed=0)
    assert dropout.samples.imu(s, 1.2) is None and dropout.samples.imu(s, 1.6) is s
    spikes = FaultSet([ImuSpikes(start_s=0.0, duration_s=10.0, probability=0.2, gyro_rad_s=5.0)], seed=3)
    out = [spikes.samples.imu(s, 0.005 * k) for k in range(2000)]
    spiked = [o for o in out if o is not None and np.abs(o.gyro_frd_rad_s).max() > 0.0]
    # binomial(2000, 0.2): mean 400, sd 17.9; ±5 sd
    assert abs(len(spiked) - 400) < 90
    for o in spiked:
        assert sorted(np.abs(o.gyro_frd_rad_s)) == pytest.approx([0.0, 0.0, 5.0])


def test_that_a_baro_step_lowers_the_pressure_by_the_isa_gradient() -> None:
    faults = FaultSet([BaroStep(start_s=1.0, duration_s=None, step_m=2.0)], seed=0)
    b = BaroSample(1.5, 101325.0, 20.0)
    assert faults.samples.baro(b, 1.5).pressure_pa == pytest.approx(101325.0 - 24.02)
    assert faults.samples.baro(b, 0.5) is b


@pytest.mark.parametrize(("rate", "seed"), [(0.1, 1), (0.5, 2)])
def test_that_packet_loss_stays_within_binomial_bounds(rate: float, seed: int) -> None:
    ch = PacketFaults[int](
        [PacketLoss(start_s=0.0, duration_s=None, rate=rate)], Channel.IMU, np.random.default_rng(seed)
    )
    n = 4000
    delivered = [p for k in range(n) for p in ch.push(k, 0.001 * k)]
    sd = math.sqrt(n * rate * (1 - rate))
    assert abs((n - len(delivered)) - n * rate) < 5 * sd
    assert delivered == sorted(delivered) and len(set(delivered)) == len(delivered)


def test_that_duplication_only_repeats_packets() -> None:
    ch = PacketFaults[int](
        [PacketDuplication(start_s=0.0, duration_s=None, rate=0.2)], Channel.UPLINK, np.random.default_rng(4)
    )
    delivered = [p for k in range(1000) for p in ch.push(k, 0.01 * k)]
    counts = Counter(delivered)
    assert set(counts) == set(range(1000)) and set(counts.values()) <= {1, 2}
    assert sum(c == 2 for c in counts.values()) == ch.duplicated > 100


def test_that_reordering_keeps_the_multiset_and_moves_packets_by_one() -> None:
    ch = PacketFaults[int](
        [PacketReorder(start_s=0.0, duration_s=5.0, rate=0.3)], Channel.DOWNLINK, np.random.default_rng(5)
    )
    delivered = [p for k in range(1000) for p in ch.push(k, 0.01 * k)] + ch.flush()
    assert sorted(delivered) == list(range(1000))
    assert delivered != list(range(1000)) and ch.reordered > 50
    assert all(abs(p - i) <= 1 for i, p in enumerate(delivered))


def test_that_packet_faults_act_only_on_their_channels_and_link_loss_on_all() -> None:
    faults = FaultSet(
        [
            PacketLoss(start_s=0.0, duration_s=None, rate=1.0, channels=(Channel.UPLINK,)),
            LinkLoss(start_s=5.0, duration_s=1.0),
        ],
        seed=0,
    )
    assert faults.packets[Channel.UPLINK].push(1, 1.0) == []
    assert faults.packets[Channel.IMU].push(1, 1.0) == [1]
    assert all(faults.packets[ch].push(1, 5.5) == [] for ch in Channel)
    assert faults.packets[Channel.IMU].push(1, 6.0) == [1]  # the link is back


def test_that_latency_gust_and_hover_throttle_are_what_the_specs_say() -> None:
    faults = FaultSet(
        [
            LatencySpike(start_s=1.0, duration_s=1.0, extra_s=0.4, sensors=(Sensor.CAMERA,)),
            WindGust(start_s=2.0, duration_s=2.0, peak_ned_m_s=(2.0, 0.0, -1.0)),
            WrongHoverThrottle(factor=1.2),
        ],
        seed=0,
    )
    assert faults.delay_s(Sensor.CAMERA, 1.5) == 0.4 and faults.delay_s(Sensor.IMU, 1.5) == 0.0
    assert faults.gust_ned_m_s(3.0) == pytest.approx([2.0, 0.0, -1.0])  # the peak, halfway
    assert faults.gust_ned_m_s(2.0) == pytest.approx([0.0, 0.0, 0.0])
    assert faults.gust_ned_m_s(4.5) == pytest.approx([0.0, 0.0, 0.0])
    assert faults.hover_throttle_factor() == pytest.approx(1.2)


def test_that_the_faults_example_scenario_loads() -> None:
    s = load_scenario(SCENARIOS / "exp-flat-floor-faults.yaml")
    assert [f.kind for f in s.faults] == ["camera_dropout", "packet_loss", "wind_gust"]


@pytest.mark.parametrize(
    ("fault", "field"),
    [
        ({"kind": "packet_loss", "rate": 1.5}, "faults[0].rate"),
        ({"kind": "packet_loss", "rat": 0.1}, "faults[0].rat"),
        ({"kind": "no_such_fault"}, "faults[0]"),
        ({"kind": "camera_dropout", "duration_s": -1.0}, "faults[0].duration_s"),
        ({"kind": "wind_gust", "duration_s": None}, "faults[0]"),
        ({"kind": "timestamp_jump", "jump_s": 0.0}, "faults[0]"),
    ],
)
def test_that_a_bad_fault_names_the_file_and_field(fault: dict[str, object], field: str) -> None:
    data = yaml.safe_load((SCENARIOS / "exp-flat-floor.yaml").read_text())
    data["faults"] = [fault]
    with pytest.raises(ConfigError) as err:
        scenario_from_dict(data, "bad.yaml")
    assert err.value.field == field and "bad.yaml" in str(err.value)
