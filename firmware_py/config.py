"""One validated configuration for controller, plant and tools.

The shipped defaults (``data/default_config.toml``) are the documented values; a user file is
merged over them key by key, then every value is checked against the schema below (type, unit in
the key name, allowed range). Any error names the key, the value and what is allowed, so a broken
configuration is refused before the runtime touches a bus.

Each section is a frozen dataclass. A field's metadata carries its limits:
``lo``/``hi`` (inclusive), ``choices`` and ``length`` for fixed-size arrays. Sections from other
modules (the suspension geometry) are plugged in the same way.
"""
from __future__ import annotations

import copy
import dataclasses
import functools
import hashlib
import json
import math
import tomllib
import typing
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any, Mapping

from firmware_py.schema import ConfigError, spec  # noqa: F401  (re-exported: config's API)
from firmware_py.types import MODE_CLI_NAMES

DEFAULT_CONFIG_RESOURCE = "default_config.toml"


# --------------------------------------------------------------------------------------------
# Sections
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class VehicleConfig:
    gravity_m_per_s2: float = spec(9.0, 10.0)
    mass_body_kg: float = spec(100.0, 100_000.0)
    mass_wheel_front_kg: float = spec(5.0, 5_000.0)
    mass_wheel_rear_kg: float = spec(5.0, 5_000.0)
    cg_to_front_axle_m: float = spec(0.1, 10.0, doc="a")
    cg_to_rear_axle_m: float = spec(0.1, 10.0, doc="b")
    cg_height_m: float = spec(0.1, 5.0, doc="CG height above ground at design load")
    inertia_xx_kg_m2: float = spec(1.0, 1e7, doc="roll inertia about the CG")
    inertia_yy_kg_m2: float = spec(1.0, 1e7, doc="pitch inertia about the CG")
    inertia_zz_kg_m2: float = spec(1.0, 1e7, doc="yaw inertia about the CG")
    imu_position_m: tuple[float, float, float] = spec(-10.0, 10.0, length=3, doc="IMU relative to CG, body axes")
    seat_position_m: tuple[float, float, float] = spec(-10.0, 10.0, length=3, doc="driver's seat relative to CG")

    @property
    def wheelbase_m(self) -> float:
        return self.cg_to_front_axle_m + self.cg_to_rear_axle_m


@dataclass(frozen=True)
class SuspensionConfig:
    spring_rate_wheel_front_N_per_m: float = spec(1e3, 1e7, doc="spring rate seen at the wheel, design position")
    spring_rate_wheel_rear_N_per_m: float = spec(1e3, 1e7)
    tire_stiffness_N_per_m: float = spec(1e4, 1e8)
    tire_damping_Ns_per_m: float = spec(0.0, 1e5)
    end_stop_stiffness_N_per_m: float = spec(1e4, 1e9, doc="initial rate of the progressive bump/rebound stops (wheel side)")
    end_stop_progression_per_m: float = spec(0.0, 1e4, doc="stop force = k x (1 + p x)")
    anti_roll_bar_rate_front_N_per_m: float = spec(0.0, 1e7, doc="wheel-side rate for opposite travel, F = k (w_l - w_r)")
    anti_roll_bar_rate_rear_N_per_m: float = spec(0.0, 1e7)
    tire_contact_length_m: float = spec(0.0, 1.5, doc="tire footprint length for road enveloping "
                                        "(moving average of the road over it); 0 = point contact")


@dataclass(frozen=True)
class DamperConfig:
    current_A: tuple[float, ...] = spec(0.0, 4.095, doc="characteristic breakpoints, increasing")
    coefficient_wheel_Ns_per_m: tuple[float, ...] = spec(0.0, 1e6, doc="coefficient at the wheel per current, increasing")
    motion_ratio: float = spec(0.1, 2.0, doc="nominal damper travel per wheel travel")
    fail_safe_current_A: float = spec(0.0, 4.095)
    current_slew_A_per_s: float = spec(0.0, 1e4, doc="0 = no slew limit")
    actuator_bandwidth_hz: float = spec(1.0, 500.0, doc="-3 dB of the 2nd-order (zeta=1) actuator")
    deenergised_current_A: float = spec(0.0, 4.095, doc="what the coil falls to when commands stop")
    command_hold_s: float = spec(0.0, 1.0, doc="driver holds the last command this long, then de-energises")


@dataclass(frozen=True)
class ComfortConfig:
    """``[controller.comfort]``: the COMFORT_RA law (firmware_py/control/comfort.py)."""
    zeta_heave: float = spec(0.0, 5.0)
    zeta_pitch: float = spec(0.0, 5.0)
    zeta_roll: float = spec(0.0, 5.0, doc="of the roll critical damping with the anti-roll bars (if included)")
    add_crossover_hz_heave: float = spec(0.0, 20.0, doc="skyhook below, acceleration-driven above; 0 = skyhook only")
    add_crossover_hz_pitch: float = spec(0.0, 20.0)
    add_crossover_hz_roll: float = spec(0.0, 20.0)
    add_gain: float = spec(0.0, 100.0, doc="gain of the acceleration-driven branch relative to the skyhook one")
    add_floor_heave_m_per_s: float = spec(0.0, 1.0, doc="|alpha a| below this stays skyhook (noise floor)")
    add_floor_pitch_rad_per_s: float = spec(0.0, 1.0)
    add_floor_roll_rad_per_s: float = spec(0.0, 1.0)
    acceleration_filter_hz: float = spec(1.0, 50.0, doc="band limit of the modal and wheel accelerations")
    saturation_aware: bool = spec(doc="re-allocate a clipped corner's residual over the others, warp zero first")
    anti_roll_bars_in_roll_damping: bool = spec(doc="roll critical damping on springs, bars and the gravity moment")
    lift_off_onset: float = spec(0.0, 2.0, doc="tire unloading (fraction of static) where the lift-off guard starts")
    lift_off_full: float = spec(0.0, 2.0, doc="... and where it is fully ground-hook; <= onset = guard off")
    end_stop_zone_m: float = spec(0.0, 0.2, doc="last part of the strut stroke where the end-stop guard firms; 0 = off")
    end_stop_horizon_s: float = spec(0.0, 1.0, doc="the remaining stroke is predicted this far ahead")
    groundhook_zeta: float = spec(0.0, 5.0, doc="wheel-hop guard: ground-hook force, fraction of the wheel-hop "
                                  "critical damping; 0 = off")
    groundhook_highpass_hz: float = spec(0.1, 40.0, doc="corner of the high-pass that isolates the strut's "
                                         "wheel-hop band")
    groundhook_fraction_onset: float = spec(0.0, 1.0, doc="share of the strut-velocity mean square above the "
                                            "high-pass where the wheel-hop guard starts")
    groundhook_fraction_full: float = spec(0.0, 1.0, doc="... and where it is fully on; <= onset = always on")
    groundhook_min_speed_m_per_s: float = spec(0.0, 1.0, doc="strut-velocity r.m.s. the guard needs (it is off "
                                               "below half of it): sensor noise alone is broadband")
    groundhook_envelope_hz: float = spec(0.01, 10.0, doc="one-pole average of the squared velocities")


@dataclass(frozen=True)
class ControllerConfig:
    default_mode: str = spec(choices=MODE_CLI_NAMES)
    zeta_heave: float = spec(0.0, 5.0)
    zeta_pitch: float = spec(0.0, 5.0)
    zeta_roll: float = spec(0.0, 5.0)
    roll_couple_split_front: float = spec(0.0, 1.0, doc="0.5 = warp zero")
    v_eps_m_per_s: float = spec(1e-5, 1.0, doc="blend band around v_rel = 0")
    allocation_condition_max: float = spec(1.0, 1e12)
    heave_velocity_corner_hz: float = spec(0.001, 10.0, doc="drift control of the integrated heave velocity")
    strut_velocity_filter_hz: float = spec(1.0, 50.0, doc="low-pass on the strut derivative")
    attitude_corner_hz: float = spec(0.001, 10.0, doc="strut attitude below, integrated gyro above")
    degraded_warp_weight: float = spec(0.0, 100.0, doc="warp row weight of the 3-corner least squares")
    groundhook_zeta: float = spec(0.0, 5.0, doc="ground-hook term added to the skyhook corner forces, "
                                  "fraction of the wheel-hop critical damping; 0 = pure skyhook")
    coefficient_filter_hz: float = spec(0.0, 40.0, doc="first-order low-pass on the coefficient demand; 0 = off")
    degressive_knee_m_per_s: float = spec(0.0, 5.0, doc="above this |v_rel| the commanded force grows with "
                                          "c_min only (degressive range); 0 = the full linear range")
    comfort: ComfortConfig = spec(doc="[controller.comfort]: the COMFORT_RA law")


@dataclass(frozen=True)
class SupervisionConfig:
    timeout_cycles: int = spec(1, 100)
    recovery_debounce_s: float = spec(0.0, 60.0)
    saturation_margin_lsb: int = spec(0, 100, doc="a value this close to the signal limit counts as saturated")
    strut_rate_max_mm_per_s: float = spec(1.0, 1e5)
    accel_rate_max_m_per_s3: float = spec(1.0, 1e6)
    gyro_rate_max_rad_per_s2: float = spec(0.1, 1e5)
    stuck_cycles: int = spec(2, 100_000, doc="identical raw value this long while others move")
    stuck_motion_min: float = spec(0.0, 1e3, doc="another strut's change (raw LSB) that witnesses a strut's motion")
    stuck_excitation_min_mm: float = spec(0.0, 100.0, doc="strut-derived heave, pitch or roll motion (mean "
                                          "deflection, mm) that witnesses an IMU signal's motion")
    stuck_body_accel_min_m_per_s2: float = spec(0.0, 100.0, doc="AccelZ change that witnesses the struts' motion")
    strut_defl_limit_mm: float = spec(1.0, 204.7, doc="plausible |strut deflection|")
    accel_limit_m_per_s2: float = spec(1.0, 32.767)
    gyro_limit_rad_per_s: float = spec(0.1, 3.2767)
    stuck_signals: tuple[str, ...] = spec(choices=(
        "StrutDefl_FL", "StrutDefl_FR", "StrutDefl_RL", "StrutDefl_RR", "AccelX", "AccelY",
        "AccelZ", "RollRate", "PitchRate", "YawRate"), doc="signals checked for a stuck value")
    e2e_window_frames: int = spec(1, 1000, doc="E2E state window: last N received frames per ID")
    e2e_errors_max: int = spec(0, 1000, doc="more E2E errors than this in the window = persisting")
    overrun_safe_count: int = spec(0, 1000, doc="this many overruns within runtime.lateness_window_s -> SAFE; 0 = never")
    bus_error_window_s: float = spec(0.01, 60.0, doc="error frames and bus errors are counted over this window")
    bus_error_frames_max: int = spec(0, 100_000, doc="more bus errors than this within the window -> SAFE")


@dataclass(frozen=True)
class RuntimeConfig:
    period_s: float = spec(0.001, 1.0)
    realtime_priority: int = spec(0, 99, doc="SCHED_FIFO priority, 0 = do not ask")
    cpu_affinity: tuple[int, ...] = spec(0, 1023, doc="empty = no pinning")
    gc_freeze: bool = spec()
    lateness_window_s: float = spec(0.1, 60.0)
    sensor_tolerance_ms: float = spec(0.0, 500.0, doc="--trigger sensor: a cycle whose sensor set is "
                                      "incomplete starts this long after the set's expected arrival")

    def validate(self) -> None:
        if not self.sensor_tolerance_ms * 1e-3 < self.period_s / 2:
            raise ConfigError("runtime.sensor_tolerance_ms", self.sensor_tolerance_ms,
                              f"must be below half the period ({self.period_s * 500:g} ms)")


def can_interfaces() -> tuple[str, ...]:
    """"" (python-can's own configuration decides) and every interface python-can knows,
    plugins included; python-can is imported only when a configuration is checked."""
    import can  # noqa: PLC0415
    return ("", *sorted(can.VALID_INTERFACES))


@dataclass(frozen=True)
class BusConfig:
    interface: str = spec(choices=can_interfaces, doc='any python-can interface (socketcan, pcan, kvaser, '
                          'vector, slcan, gs_usb, virtual, udp_multicast, ...); "" = python-can\'s own '
                          'configuration (can.rc, CAN_INTERFACE, [susp-controller] of ~/.canrc)')
    channel: str = spec(doc='e.g. "can0", "PCAN_USBBUS1", "0"; "" = the interface\'s default')
    bitrate: int = spec(10_000, 1_000_000, doc="nominal bit rate, bit/s (socketcan: set with ip link)")
    fd: bool = spec(doc="CAN FD")
    data_bitrate: int = spec(0, 12_000_000, doc="CAN FD data phase bit rate, bit/s; 0 = not set")
    kwargs: dict[str, Any] = spec(doc="[bus.kwargs]: further keyword arguments of the python-can bus "
                                  "class (strings, numbers, booleans), as --bus-kwargs gives them")
    receive_buffer_bytes: int = spec(0, 1 << 30, doc="SO_RCVBUF(FORCE) for the bus socket; 0 = leave")


@dataclass(frozen=True)
class LoggingConfig:
    rotate_max_bytes: int = spec(0, 1 << 40, doc="0 = no rotation")
    rotate_count: int = spec(1, 10_000)
    compress_rotated: bool = spec()


@dataclass(frozen=True)
class EstimatorConfig:
    state_file: str = spec(doc="the estimates' learnt state kept across restarts (JSON); "
                           "empty = none; run --state-file overrides")
    state_write_interval_s: float = spec(0.1, 3600.0)
    state_max_age_s: float = spec(0.0, 1e9)
    heave_offset_max_m_per_s2: float = spec(0.0, 10.0, doc="a stored offset beyond this is ignored")


@dataclass(frozen=True)
class PlantConfig:
    step_hz: float = spec(500.0, 100_000.0)
    strut_noise_mm: float = spec(0.0, 10.0)
    accel_noise_m_per_s2: float = spec(0.0, 10.0)
    gyro_noise_rad_per_s: float = spec(0.0, 1.0)
    accel_bias_m_per_s2: tuple[float, float, float] = spec(-5.0, 5.0, length=3)
    gyro_bias_rad_per_s: tuple[float, float, float] = spec(-0.5, 0.5, length=3)
    sensor_phase_s: float = spec(0.0, 0.01, doc="offset of the sensor frames within the 10 ms cycle")


# Sections contributed by other modules register here (name -> dataclass).
EXTRA_SECTIONS: dict[str, type] = {}


def _geometry_section() -> type | None:
    try:
        from firmware_py.kinematics.geometry import GeometryConfig  # noqa: PLC0415
    except ImportError:
        return None
    return GeometryConfig


@dataclass(frozen=True)
class Config:
    vehicle: VehicleConfig
    suspension: SuspensionConfig
    damper: DamperConfig
    controller: ControllerConfig
    supervision: SupervisionConfig
    runtime: RuntimeConfig
    bus: BusConfig
    logging: LoggingConfig
    estimator: EstimatorConfig
    plant: PlantConfig
    geometry: Any = None
    source: str = "<defaults>"
    sha256: str = ""

    def to_dict(self) -> dict:
        out: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if dataclasses.is_dataclass(v):
                out[f.name] = _to_plain(v)
        out["damper"].update(_damper_derived(self))
        return out

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)


def _damper_derived(cfg: Config) -> dict:
    d = cfg.damper
    return {"coefficient_min_wheel_Ns_per_m": min(d.coefficient_wheel_Ns_per_m),
            "coefficient_max_wheel_Ns_per_m": max(d.coefficient_wheel_Ns_per_m)}


def _to_plain(obj: Any) -> Any:
    if dataclasses.is_dataclass(obj):
        return {f.name: _to_plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, tuple):
        return [_to_plain(v) for v in obj]
    if isinstance(obj, dict):
        return dict(obj)
    return obj


# --------------------------------------------------------------------------------------------
# Validation
# --------------------------------------------------------------------------------------------
def _check_number(key: str, value: Any, meta: Mapping, integer: bool) -> float | int:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(key, value, "must be an integer" if integer else "must be a number")
    if integer and not isinstance(value, int):
        raise ConfigError(key, value, "must be an integer")
    if not math.isfinite(value):
        raise ConfigError(key, value, "must be finite")
    lo, hi = meta.get("lo"), meta.get("hi")
    if (lo is not None and value < lo) or (hi is not None and value > hi):
        raise ConfigError(key, value, f"allowed range is [{lo}, {hi}]")
    return value if integer else float(value)


def _convert(key: str, value: Any, tp: Any, meta: Mapping) -> Any:
    origin = typing.get_origin(tp)
    if origin is dict:
        return _free_table(key, value)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, Mapping):
            raise ConfigError(key, value, "must be a table")
        return build_section(tp, value, key)
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(key, value, "must be an array")
        length = meta.get("length")
        if length is not None and len(value) != length:
            raise ConfigError(key, value, f"must have exactly {length} elements")
        elem = args[0]
        return tuple(_convert(f"{key}[{i}]", v, elem, meta) for i, v in enumerate(value))
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(key, value, "must be true or false")
        return value
    if tp is int:
        return _check_number(key, value, meta, True)
    if tp is float:
        return _check_number(key, value, meta, False)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(key, value, "must be a string")
        choices = _choices(meta)
        if choices and value not in choices:
            raise ConfigError(key, value, f"must be one of {', '.join(repr(c) if c == '' else c for c in choices)}")
        return value
    raise TypeError(f"unsupported schema type for {key}: {tp}")  # a programming error, not input


FREE_TABLE_VALUE_TYPES = (str, int, float, bool)


def _free_table(key: str, value: Any) -> dict:
    """A table of keyword arguments for another library (e.g. [bus.kwargs]): any names, scalar
    values."""
    if not isinstance(value, Mapping):
        raise ConfigError(key, value, "must be a table")
    for name, item in value.items():
        if not isinstance(item, FREE_TABLE_VALUE_TYPES):
            raise ConfigError(f"{key}.{name}", item, "must be a string, a number or true/false")
        if isinstance(item, float) and not math.isfinite(item):
            raise ConfigError(f"{key}.{name}", item, "must be finite")
    return dict(value)


def _choices(meta: Mapping) -> tuple | None:
    choices = meta.get("choices")
    return choices() if callable(choices) else choices


@functools.lru_cache(maxsize=None)
def _type_hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def build_section(cls: type, values: Mapping, prefix: str) -> Any:
    hints = _type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls) if f.init]
    for k in values:
        if k not in names:
            raise ConfigError(f"{prefix}.{k}", values[k], f"unknown key (known: {', '.join(names)})")
    kwargs = {}
    for f in dataclasses.fields(cls):
        if not f.init:
            continue
        key = f"{prefix}.{f.name}"
        if f.name not in values:
            raise ConfigError(key, None, "missing")
        kwargs[f.name] = _convert(key, values[f.name], hints[f.name], f.metadata)
    obj = cls(**kwargs)
    check = getattr(obj, "validate", None)
    if callable(check):
        check()  # cross-field checks of the section; raise ConfigError
    return obj


def _merge(base: dict, over: Mapping, prefix: str = "", free: frozenset[str] = frozenset()) -> dict:
    out = dict(base)
    for k, v in over.items():
        key = f"{prefix}{k}"
        if key in free and isinstance(v, Mapping) and isinstance(base.get(k), Mapping):
            out[k] = {**base[k], **v}          # any names: checked when the section is built
        elif isinstance(v, Mapping) and isinstance(base.get(k), Mapping):
            out[k] = _merge(base[k], v, key + ".", free)
        elif k not in base:
            raise ConfigError(key, v, "unknown key")
        else:
            out[k] = v
    return out


@functools.lru_cache(maxsize=1)
def default_config_text() -> str:
    return resources.files("firmware_py.data").joinpath(DEFAULT_CONFIG_RESOURCE).read_text("utf-8")


@functools.lru_cache(maxsize=1)
def _default_tables() -> dict:
    return _parse_toml(default_config_text(), "<defaults>")


def _parse_toml(text: str, source: str) -> dict:
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(source, "<file>", f"not valid TOML: {exc}") from None


def _section_types() -> dict[str, type]:
    hints = _type_hints(Config)
    sections = {f.name: hints[f.name] for f in dataclasses.fields(Config)
                if dataclasses.is_dataclass(hints[f.name])}
    geometry = _geometry_section()
    if geometry is not None:
        sections["geometry"] = geometry
    sections.update(EXTRA_SECTIONS)
    return sections


def _free_table_keys() -> frozenset[str]:
    """Dotted keys of the tables whose names are not ours (fields typed ``dict``)."""
    out: set[str] = set()

    def walk(cls: type, prefix: str) -> None:
        hints = _type_hints(cls)
        for f in dataclasses.fields(cls):
            tp = hints[f.name]
            if typing.get_origin(tp) is dict:
                out.add(f"{prefix}{f.name}")
            elif dataclasses.is_dataclass(tp):
                walk(tp, f"{prefix}{f.name}.")

    for name, cls in _section_types().items():
        walk(cls, f"{name}.")
    return frozenset(out)


def load_config(path: str | Path | None = None, overrides: Mapping | None = None) -> Config:
    """Load defaults, merge the user's file and ``overrides`` over them, validate everything."""
    # A copy: the cached parse is shared by every load.
    raw = copy.deepcopy(_default_tables())
    source = "<defaults>"
    if path is not None:
        p = Path(path)
        try:
            user_text = p.read_text("utf-8")
        except OSError as exc:
            raise ConfigError(str(p), "<file>", f"cannot be read: {exc.strerror}") from None
        except UnicodeDecodeError:
            raise ConfigError(str(p), "<file>", "must be UTF-8 text") from None
        raw = _merge(raw, _parse_toml(user_text, str(p)), free=_free_table_keys())
        source = str(p)
    if overrides:
        raw = _merge(raw, overrides, free=_free_table_keys())
    sections = _section_types()
    built: dict[str, Any] = {}
    for name, cls in sections.items():
        if name not in raw:
            raise ConfigError(name, None, "missing section")
        if not isinstance(raw[name], Mapping):
            raise ConfigError(name, raw[name], "must be a table")
        built[name] = build_section(cls, raw[name], name)
    for name in raw:
        if name not in sections:
            raise ConfigError(name, raw[name], f"unknown section (known: {', '.join(sections)})")
    digest = hashlib.sha256(json.dumps(raw, sort_keys=True).encode()).hexdigest()
    cfg = Config(**built, source=source, sha256=digest)
    _cross_checks(cfg)
    return cfg


def _cross_checks(cfg: Config) -> None:
    d = cfg.damper
    if len(d.current_A) != len(d.coefficient_wheel_Ns_per_m) or len(d.current_A) < 2:
        raise ConfigError("damper.coefficient_wheel_Ns_per_m", list(d.coefficient_wheel_Ns_per_m),
                          f"needs >= 2 values, as many as damper.current_A ({len(d.current_A)})")
    if any(b <= a for a, b in zip(d.current_A, d.current_A[1:])):
        raise ConfigError("damper.current_A", list(d.current_A), "must be strictly increasing")
    if any(b <= a for a, b in zip(d.coefficient_wheel_Ns_per_m, d.coefficient_wheel_Ns_per_m[1:])):
        raise ConfigError("damper.coefficient_wheel_Ns_per_m", list(d.coefficient_wheel_Ns_per_m),
                          "must be strictly increasing with current (the inverse map needs it)")
    for key in ("fail_safe_current_A", "deenergised_current_A"):
        v = getattr(d, key)
        if not d.current_A[0] <= v <= d.current_A[-1]:
            raise ConfigError(f"damper.{key}", v, f"allowed range is [{d.current_A[0]}, {d.current_A[-1]}]")
    _check_geometry_matches_vehicle(cfg)


# The geometry's tire contacts and the vehicle's lumped dimensions describe one body: a mismatch
# larger than this (1 mm) means the two sections were edited apart.
_GEOMETRY_VEHICLE_TOLERANCE_M = 1e-3


def _check_geometry_matches_vehicle(cfg: Config) -> None:
    if cfg.geometry is None:
        return
    v = cfg.vehicle
    for axle_name, x_expected, source in (("front", v.cg_to_front_axle_m, "vehicle.cg_to_front_axle_m"),
                                          ("rear", -v.cg_to_rear_axle_m, "-vehicle.cg_to_rear_axle_m")):
        tc = getattr(cfg.geometry, axle_name).TC
        if abs(tc[0] - x_expected) > _GEOMETRY_VEHICLE_TOLERANCE_M:
            raise ConfigError(f"geometry.{axle_name}.TC", list(tc),
                              f"TC x must equal {source} = {x_expected} m")
        if abs(tc[2] + v.cg_height_m) > _GEOMETRY_VEHICLE_TOLERANCE_M:
            raise ConfigError(f"geometry.{axle_name}.TC", list(tc),
                              f"TC z must equal -vehicle.cg_height_m = {-v.cg_height_m} m")


# --------------------------------------------------------------------------------------------
# JSON Schema (``python -m firmware_py config --schema``), generated from the same field specs
# that validate a loaded file, so an editor's check and the controller's check cannot drift.
# --------------------------------------------------------------------------------------------
JSON_SCHEMA_DIALECT = "https://json-schema.org/draft/2020-12/schema"


def _json_type(tp: Any, meta: Mapping, default: Any) -> dict:
    if dataclasses.is_dataclass(tp):
        return _section_schema(tp, default if isinstance(default, Mapping) else {})
    out: dict[str, Any] = {}
    if typing.get_origin(tp) is dict:
        out["type"] = "object"
        out["additionalProperties"] = {"type": ["string", "integer", "number", "boolean"]}
    elif typing.get_origin(tp) is tuple:
        out["type"] = "array"
        out["items"] = _json_type(typing.get_args(tp)[0], meta, None)
        if meta.get("length") is not None:
            out["minItems"] = out["maxItems"] = meta["length"]
    elif tp is bool:
        out["type"] = "boolean"
    elif tp is int or tp is float:
        out["type"] = "integer" if tp is int else "number"
        if meta.get("lo") is not None:
            out["minimum"] = meta["lo"]
        if meta.get("hi") is not None:
            out["maximum"] = meta["hi"]
    elif tp is str:
        out["type"] = "string"
        if _choices(meta):
            out["enum"] = list(_choices(meta))
    else:
        raise TypeError(f"unsupported schema type: {tp}")  # a programming error, not input
    if meta.get("doc"):
        out["description"] = meta["doc"]
    if default is not None:
        out["default"] = default
    return out


def _section_schema(cls: type, defaults: Mapping) -> dict:
    hints = _type_hints(cls)
    properties = {f.name: _json_type(hints[f.name], f.metadata, defaults.get(f.name))
                  for f in dataclasses.fields(cls) if f.init}
    # a user's file is merged over the shipped defaults: every key is optional, none is unknown
    return {"type": "object", "properties": properties, "additionalProperties": False}


def json_schema() -> dict:
    """The JSON Schema of a configuration file (every section, limits, choices, shipped defaults)."""
    defaults = _default_tables()
    sections = {name: _section_schema(cls, defaults.get(name, {}))
                for name, cls in _section_types().items()}
    return {"$schema": JSON_SCHEMA_DIALECT, "title": "susp-controller configuration",
            "description": "TOML merged over the shipped defaults (firmware_py/data/default_config.toml)",
            "type": "object", "properties": sections, "additionalProperties": False}
