"""The vehicle as built: the plant's own parameters, apart from the controller's calibration.

A vehicle is a TOML file of ``plant_sim/data`` (``nominal``, ``mismatch``) or any path. A file
either states every value (``nominal.toml``) or names a ``base`` vehicle and a ``[deviation]``
table applied to it (``mismatch.toml``), so a preset says what differs, and nothing else. Values
can be overridden per key (``load_vehicle(name, overrides={"suspension": {...}})``), for studies
and tests.

Deviations (all optional, the nominal part when absent):

- ``payload_mass_fraction`` f and ``cg_raise_m`` h: a payload of f times the body mass, a point
  mass placed so that the loaded CG is h above the unloaded one (at h (1 + f) / f above it, on
  the CG's x and y). The body points are kept on the body and so move h down relative to the new
  CG; the inertias about the new CG follow from the parallel-axis theorem. The springs keep the
  preload of the unloaded vehicle, so the loaded one sags.
- ``damper_force_scale``: the damper delivers this fraction of its nominal force.
- ``tire_stiffness_scale``: tire rate over nominal (the tire's free radius stays as built).

Every key is checked (unknown keys and wrong types are refused with the key named).
"""
from __future__ import annotations

import dataclasses
import math
import tomllib
import types
import typing
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any, Mapping

Point = tuple[float, float, float]
PRESETS = ("nominal", "mismatch")
DEFAULT_VEHICLE = "nominal"


class VehicleParamsError(ValueError):
    """A vehicle file or override that cannot describe a vehicle."""


@dataclass(frozen=True)
class VehicleBody:
    gravity_m_per_s2: float
    mass_body_kg: float
    mass_wheel_front_kg: float
    mass_wheel_rear_kg: float
    cg_height_m: float
    inertia_xx_kg_m2: float
    inertia_yy_kg_m2: float
    inertia_zz_kg_m2: float
    imu_position_m: Point
    seat_position_m: Point


@dataclass(frozen=True)
class Suspension:
    spring_rate_wheel_front_N_per_m: float
    spring_rate_wheel_rear_N_per_m: float
    tire_stiffness_N_per_m: float
    tire_damping_Ns_per_m: float
    end_stop_stiffness_N_per_m: float
    end_stop_progression_per_m: float
    anti_roll_bar_rate_front_N_per_m: float
    anti_roll_bar_rate_rear_N_per_m: float
    tire_contact_length_m: float
    # None: the springs are preloaded for this very vehicle (it rests at the design position).
    spring_preload_body_mass_kg: float | None = None
    # None: the tires' free radius puts this very vehicle's wheels at the design height at rest.
    tire_design_deflection_front_m: float | None = None
    tire_design_deflection_rear_m: float | None = None


@dataclass(frozen=True)
class Damper:
    """How the vehicle's dampers are installed; the semi-active damper itself (valve, drivers)
    is ``plant_sim.damper`` (plant_sim/data/damper.toml)."""
    force_scale: float
    motion_ratio: float


@dataclass(frozen=True)
class Sensors:
    step_hz: float
    strut_noise_mm: float
    accel_noise_m_per_s2: float
    gyro_noise_rad_per_s: float
    accel_bias_m_per_s2: Point
    gyro_bias_rad_per_s: Point
    sensor_phase_s: float


@dataclass(frozen=True)
class Drive:
    standstill_s: float
    acceleration_m_per_s2: float
    lead_s: float


@dataclass(frozen=True)
class Axle:
    """One axle's left-corner hard points (body points relative to the CG, m) and strut data; the
    right corner is the mirror image (y -> -y)."""
    LF: Point
    LR: Point
    UF: Point
    UR: Point
    SU: Point
    SL: Point
    LBJ: Point
    UBJ: Point
    TC: Point
    design_strut_length_m: float
    free_stroke_bump_m: float
    free_stroke_rebound_m: float
    stroke_margin_m: float
    tire_radius_m: float

    @property
    def deflection_min_m(self) -> float:
        return -(self.free_stroke_rebound_m + self.stroke_margin_m)

    @property
    def deflection_max_m(self) -> float:
        return self.free_stroke_bump_m + self.stroke_margin_m


@dataclass(frozen=True)
class Geometry:
    front: Axle
    rear: Axle


@dataclass(frozen=True)
class VehicleParams:
    name: str
    vehicle: VehicleBody
    suspension: Suspension
    damper: Damper
    sensors: Sensors
    drive: Drive
    geometry: Geometry

    @property
    def wheelbase_m(self) -> float:
        return self.geometry.front.TC[0] - self.geometry.rear.TC[0]

    def spring_preload_mass_kg(self) -> float:
        s = self.suspension
        return self.vehicle.mass_body_kg if s.spring_preload_body_mass_kg is None else s.spring_preload_body_mass_kg

    def design_tire_loads_N(self, body_mass_kg: float | None = None) -> tuple[float, float]:
        """Static tire load per corner (front, rear) of a body of this mass (default: this
        vehicle's) resting on the axles by the moment balance about its CG."""
        v, g = self.vehicle, self.vehicle.gravity_m_per_s2
        m = v.mass_body_kg if body_mass_kg is None else body_mass_kg
        x_f, x_r = self.geometry.front.TC[0], self.geometry.rear.TC[0]
        wb = x_f - x_r
        return (m * g * (-x_r) / wb / 2.0 + v.mass_wheel_front_kg * g,
                m * g * x_f / wb / 2.0 + v.mass_wheel_rear_kg * g)

    def tire_design_deflections_m(self) -> tuple[float, float]:
        """Tire deflection at the design wheel height (the tires' free radius, as built)."""
        s = self.suspension
        loads = self.design_tire_loads_N()
        kt = s.tire_stiffness_N_per_m
        front = loads[0] / kt if s.tire_design_deflection_front_m is None else s.tire_design_deflection_front_m
        rear = loads[1] / kt if s.tire_design_deflection_rear_m is None else s.tire_design_deflection_rear_m
        return front, rear

    def to_tables(self) -> dict:
        """The vehicle in its file's layout (derived values left out)."""
        plain = dataclasses.asdict(self)
        plain.pop("name")
        for section in plain.values():
            for key in [k for k, v in section.items() if v is None]:
                section.pop(key)
        return plain


_SECTIONS = {"vehicle": VehicleBody, "suspension": Suspension, "damper": Damper, "sensors": Sensors,
             "drive": Drive}
_DEVIATIONS = ("payload_mass_fraction", "cg_raise_m", "damper_force_scale", "tire_stiffness_scale")
_POINT_NAMES = ("LF", "LR", "UF", "UR", "SU", "SL", "LBJ", "UBJ", "TC")


def _convert(key: str, value: Any, tp: Any) -> Any:
    origin = typing.get_origin(tp)
    if origin is typing.Union or origin is types.UnionType:
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        return None if value is None else _convert(key, value, args[0])
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise VehicleParamsError(f"{key} = {value!r}: expected a list of numbers")
        args = typing.get_args(tp)
        if len(args) != 2 or args[1] is not Ellipsis:
            if len(value) != len(args):
                raise VehicleParamsError(f"{key} = {value!r}: expected {len(args)} numbers")
        return tuple(_convert(f"{key}[{i}]", v, float) for i, v in enumerate(value))
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise VehicleParamsError(f"{key} = {value!r}: expected a number")
    value = float(value)
    if not math.isfinite(value):
        raise VehicleParamsError(f"{key} = {value!r}: expected a finite number")
    return value


def _build(cls: type, values: Mapping, prefix: str) -> Any:
    if not isinstance(values, Mapping):
        raise VehicleParamsError(f"[{prefix}] must be a table")
    hints = typing.get_type_hints(cls)
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise VehicleParamsError(f"{prefix}.{unknown[0]}: unknown key (known: {', '.join(sorted(known))})")
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name not in values:
            if f.default is dataclasses.MISSING:
                raise VehicleParamsError(f"{prefix}.{f.name}: missing")
            continue
        kwargs[f.name] = _convert(f"{prefix}.{f.name}", values[f.name], hints[f.name])
    return cls(**kwargs)


def _merge(base: dict, over: Mapping) -> dict:
    out = dict(base)
    for key, value in over.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = _merge(out[key], value)
        else:
            out[key] = value
    return out


def preset_path(name: str) -> Path:
    return Path(str(resources.files("plant_sim.data").joinpath(f"{name}.toml")))


def _resolve(name_or_path: str | Path) -> tuple[str, Path]:
    text = str(name_or_path)
    if text in PRESETS:
        return text, preset_path(text)
    path = Path(text)
    if path.suffix == ".toml" or path.exists():
        if not path.is_file():
            raise VehicleParamsError(f"vehicle file {path} does not exist")
        return path.stem, path
    raise VehicleParamsError(f"unknown vehicle {text!r}: give a preset ({', '.join(PRESETS)}) or a .toml file")


def _read(path: Path) -> dict:
    try:
        return tomllib.loads(path.read_text("utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise VehicleParamsError(f"{path}: not valid TOML ({exc})") from None


def _tables(name_or_path: str | Path, depth: int = 0) -> tuple[str, dict, dict]:
    """(name, full tables, deviation) of a vehicle file, its base resolved."""
    if depth > 4:
        raise VehicleParamsError(f"vehicle {name_or_path}: base chain too deep (a cycle?)")
    name, path = _resolve(name_or_path)
    doc = _read(path)
    base = doc.pop("base", None)
    deviation = doc.pop("deviation", {})
    if base is None:
        return name, doc, deviation
    if not isinstance(base, str):
        raise VehicleParamsError(f"{path}: base = {base!r}: expected a vehicle name")
    _, base_doc, base_dev = _tables(base if base in PRESETS else path.parent / f"{base}.toml", depth + 1)
    if base_dev:
        raise VehicleParamsError(f"{path}: base {base!r} has deviations itself; use a full vehicle as base")
    return name, _merge(base_doc, doc), deviation


def _from_tables(name: str, doc: Mapping) -> VehicleParams:
    known = set(_SECTIONS) | {"geometry"}
    unknown = sorted(set(doc) - known)
    if unknown:
        raise VehicleParamsError(f"[{unknown[0]}]: unknown section (known: {', '.join(sorted(known))})")
    sections = {}
    for key, cls in _SECTIONS.items():
        sections[key] = _build(cls, doc.get(key, {}), key)
    geometry = doc.get("geometry", {})
    if not isinstance(geometry, Mapping) or set(geometry) != {"front", "rear"}:
        raise VehicleParamsError("[geometry] needs exactly the tables [geometry.front] and [geometry.rear]")
    geo = Geometry(_build(Axle, geometry["front"], "geometry.front"), _build(Axle, geometry["rear"], "geometry.rear"))
    params = VehicleParams(name=name, geometry=geo, **sections)
    _check(params)
    return params


def _check(p: VehicleParams) -> None:
    positive = {"vehicle.mass_body_kg": p.vehicle.mass_body_kg, "vehicle.mass_wheel_front_kg": p.vehicle.mass_wheel_front_kg,
                "vehicle.mass_wheel_rear_kg": p.vehicle.mass_wheel_rear_kg, "vehicle.inertia_xx_kg_m2": p.vehicle.inertia_xx_kg_m2,
                "vehicle.inertia_yy_kg_m2": p.vehicle.inertia_yy_kg_m2, "vehicle.cg_height_m": p.vehicle.cg_height_m,
                "suspension.tire_stiffness_N_per_m": p.suspension.tire_stiffness_N_per_m,
                "suspension.spring_rate_wheel_front_N_per_m": p.suspension.spring_rate_wheel_front_N_per_m,
                "suspension.spring_rate_wheel_rear_N_per_m": p.suspension.spring_rate_wheel_rear_N_per_m,
                "damper.force_scale": p.damper.force_scale, "damper.motion_ratio": p.damper.motion_ratio,
                "sensors.step_hz": p.sensors.step_hz}
    for key, value in positive.items():
        if not value > 0.0:
            raise VehicleParamsError(f"{key} = {value!r}: must be > 0")
    nonneg = {"drive.standstill_s": p.drive.standstill_s, "drive.acceleration_m_per_s2": p.drive.acceleration_m_per_s2, "drive.lead_s": p.drive.lead_s,
              "suspension.tire_contact_length_m": p.suspension.tire_contact_length_m}
    for key, value in nonneg.items():
        if value < 0.0:
            raise VehicleParamsError(f"{key} = {value!r}: must be >= 0")
    if p.geometry.front.TC[0] <= p.geometry.rear.TC[0]:
        raise VehicleParamsError("geometry.front.TC: the front tire contact must be ahead of the rear one")


def _shift_body_points(axle: Axle, dz: float) -> Axle:
    moved = {n: (getattr(axle, n)[0], getattr(axle, n)[1], getattr(axle, n)[2] + dz) for n in _POINT_NAMES}
    return dataclasses.replace(axle, **moved)


def apply_deviation(params: VehicleParams, deviation: Mapping, name: str | None = None) -> VehicleParams:
    """The vehicle ``params`` with the deviations of the module docstring applied."""
    unknown = sorted(set(deviation) - set(_DEVIATIONS))
    if unknown:
        raise VehicleParamsError(f"deviation.{unknown[0]}: unknown key (known: {', '.join(_DEVIATIONS)})")
    dev = {k: _convert(f"deviation.{k}", v, float) for k, v in deviation.items()}
    f = dev.get("payload_mass_fraction", 0.0)
    h = dev.get("cg_raise_m", 0.0)
    if f < 0.0 or (h != 0.0 and f == 0.0):
        raise VehicleParamsError(f"deviation.payload_mass_fraction = {f}: must be >= 0, and > 0 to raise the CG")
    v, s = params.vehicle, params.suspension
    # The springs and tires stay as built for the unloaded vehicle.
    front_def, rear_def = params.tire_design_deflections_m()
    suspension = dataclasses.replace(
        s, spring_preload_body_mass_kg=params.spring_preload_mass_kg(),
        tire_design_deflection_front_m=front_def, tire_design_deflection_rear_m=rear_def,
        tire_stiffness_N_per_m=s.tire_stiffness_N_per_m * dev.get("tire_stiffness_scale", 1.0))
    vehicle, geometry = v, params.geometry
    if f > 0.0:
        m0, mp = v.mass_body_kg, f * v.mass_body_kg
        payload_height = h * (m0 + mp) / mp      # above the unloaded CG
        # Parallel axis: the unloaded body's CG is h below the new CG, the payload above it.
        arm = m0 * h * h + mp * (payload_height - h) ** 2
        vehicle = dataclasses.replace(
            v, mass_body_kg=m0 + mp, cg_height_m=v.cg_height_m + h,
            inertia_xx_kg_m2=v.inertia_xx_kg_m2 + arm, inertia_yy_kg_m2=v.inertia_yy_kg_m2 + arm,
            inertia_zz_kg_m2=v.inertia_zz_kg_m2,
            imu_position_m=(v.imu_position_m[0], v.imu_position_m[1], v.imu_position_m[2] - h),
            seat_position_m=(v.seat_position_m[0], v.seat_position_m[1], v.seat_position_m[2] - h))
        geometry = Geometry(_shift_body_points(geometry.front, -h), _shift_body_points(geometry.rear, -h))
    damper = dataclasses.replace(params.damper, force_scale=params.damper.force_scale * dev.get("damper_force_scale", 1.0))
    out = dataclasses.replace(params, name=name or params.name, vehicle=vehicle, suspension=suspension,
                              damper=damper, geometry=geometry)
    _check(out)
    return out


def load_vehicle(name_or_path: str | Path | VehicleParams = DEFAULT_VEHICLE,
                 overrides: Mapping | None = None) -> VehicleParams:
    """The vehicle ``nominal``, ``mismatch`` or a TOML file; ``overrides`` (nested tables, the
    file's layout) are merged over the file before its deviations are applied."""
    if isinstance(name_or_path, VehicleParams):
        if overrides:
            return _from_tables(name_or_path.name, _merge(name_or_path.to_tables(), overrides))
        return name_or_path
    name, doc, deviation = _tables(name_or_path)
    if overrides:
        doc = _merge(doc, overrides)
    params = _from_tables(name, doc)
    return apply_deviation(params, deviation, name) if deviation else params
