"""Timestamped samples that every driver produces: the hand-off from bytes to the pipeline.

Conventions (../shared/spec/conventions.md, "IMU samples" and "Time"): SI units, IMU data as
increments in the sensor frame (never rotated by a driver), attitude-reference angles already in
our signs (roll + starboard down, pitch + bow up, heading clockwise from true north). A value the
device did not send is None, never 0.
"""
from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(slots=True)
class ImuSample:
    """One IMU sample: increments over the interval that ends at ``t_sensor``."""

    t_sensor: float                      # s, device clock, unwrapped, monotonic
    dtheta_s: tuple[float, float, float]  # rad, angular increment, sensor frame
    dv_s: tuple[float, float, float] | None  # m/s, velocity increment, sensor frame; None
                                          # when the datagram carries no accelerometer
    dt: float                             # s, nominal sample interval
    t_host_ns: int | None = None          # CLOCK_REALTIME ns of arrival minus latency
    counter: int | None = None            # raw device counter, if any
    latency_s: float | None = None        # latency the device itself reported
    valid: bool = True                    # False when any status bit says the data is bad
    converted_from_rate: bool = False     # True when the device sent rates, not increments
    flags: tuple[str, ...] = ()           # named status bits that are set
    temperature_c: float | None = None
    extra: dict = field(default_factory=dict)  # anything else decoded (inclinometer, raw status)


@dataclass
class AttitudeSample:
    """One attitude-reference (OCTANS/PHINS) output cycle, in our conventions.

    Not a slots class (unlike ImuSample), on purpose: its plain defaults then stay class
    attributes, so the NMEA driver's per-cycle makers (``octans_nmea._sample_maker``) store
    only the two or three fields a cycle sets, not all 18 (0.11 us against 0.19 us a sample,
    at up to a few hundred thousand samples a second in bulk reads). Fields, ``==``, ``repr``
    and ``dataclasses.fields`` are those of the class either way; every default is immutable
    (``extra`` has a factory), so no sample can change another's.
    """

    t_host_ns: int | None = None          # CLOCK_REALTIME ns of arrival minus latency
    t_sensor: float | None = None         # s, device time (UTC of day or validity time), if sent
    roll_deg: float | None = None         # + starboard down
    pitch_deg: float | None = None        # + bow up
    heading_true_deg: float | None = None  # clockwise from true north, [0, 360)
    # iXblue vessel-frame motion (XV1 forward, XV2 port, XV3 up), when the device sends it
    surge_m: float | None = None
    sway_m: float | None = None           # + port
    heave_m: float | None = None          # + up
    surge_speed_mps: float | None = None
    sway_speed_mps: float | None = None   # + port
    heave_speed_mps: float | None = None  # + up
    heading_std_deg: float | None = None
    roll_std_deg: float | None = None
    pitch_std_deg: float | None = None
    latency_s: float | None = None        # latency the device itself reported
    valid: bool = True                    # False when the device flags heading/roll/pitch invalid
    flags: tuple[str, ...] = ()           # named status bits that are set
    extra: dict = field(default_factory=dict)  # anything else decoded (position, speeds, ...)


# CPython (3.11+) shares one attribute-key table among a class's instances, laid out by the
# first instance's stores. Made here by the class itself, so it is in field order: when a
# driver's maker (octans_nmea._sample_maker), storing only two or three fields, made the first
# one, every sample later built by the class was 10-15 % slower to make and compare.
AttitudeSample()
