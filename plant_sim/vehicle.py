"""The full-vehicle plant: body on the roll axis, four wheels on the linkage, dampers with their
actuators, unilateral tires, end stops, and the vehicle's sensors and damper drivers on CAN.

``VehiclePlant`` integrates ``plant_sim.dynamics`` at the fixed step ``sensors.step_hz`` (RK4),
deterministic for a given seed. The vehicle is the one as built (``plant_sim.params``), never the
controller's configuration. Time is simulation time in seconds from the start: t = 0 at rest, in
static equilibrium on flat ground before the track; the vehicle accelerates to the run's speed,
drives on flat ground, and onto the track over its ramp (``DriveProfile``).
With ``start_at_rest=False`` it starts at the track's start at speed instead (unit studies).
"""
from __future__ import annotations

import bisect
import math
from dataclasses import dataclass

from pathlib import Path

import can
import numpy as np
import scipy.optimize

from plant_sim import codec
from plant_sim import dynamics as dyn
from plant_sim.damper import PlantDamper, load_plant_damper
from plant_sim.kintables import Q_S, build_tables, evaluate, pack_for_kernel
from plant_sim.params import VehicleParams, load_vehicle
from plant_sim.tracks import FADE_IN_M, Track

DAMPER_CMD = codec.frame_id("DAMPER_CMD")
MODE_REQUEST_DEFAULT = codec.mode_request_value("SKYHOOK_RA")
# The static equilibrium is solved to this residual acceleration (m/s^2, rad/s^2).
EQUILIBRIUM_TOLERANCE = 1e-10

CORNERS = ("fl", "fr", "rl", "rr")
DAMPER_MODELS = ("semi-active", "passive", "passive-ride", "passive-handling", "none")
# Linear passive references: fractions of the per-corner heave critical damping at the wheel.
ZETA_PASSIVE_RIDE = 0.3
ZETA_PASSIVE_HANDLING = 0.7
# Sensor frames of one cycle leave the gateway back to back: one 8-byte classic frame with
# stuffing at 500 kbit/s takes ~0.25 ms on the wire.
FRAME_SPACING_S = 0.25e-3
SENSOR_PERIOD_S = 0.01
MODE_REQ_EVERY = 10
# The measured sensor frames and their signals, in ``VehiclePlant._true_sensor_vector`` order.
SENSOR_FRAMES = (
    ("STRUT_POS", tuple(f"StrutDefl_{c.upper()}" for c in CORNERS)),
    ("IMU_ACCEL", ("AccelX", "AccelY", "AccelZ")),
    ("IMU_RATE", ("RollRate", "PitchRate", "YawRate")),
)
SENSOR_FRAME_STARTS = (0, 4, 7)
N_SENSOR_VALUES = 10


@dataclass(frozen=True)
class DegressivePassiveDamper:
    """The "real" passive damper (THEORY.md §6: non-linear, degressive, rebound stiffer than
    bump). Damper side (force along the strut per strut speed), piecewise linear: the low-speed
    slope up to a knee, a fraction of it above (the blow-off valves open).

    A heavy off-road vehicle's production damper is tuned for handling, payload and end-stop
    protection, i.e. firmer than the ride optimum (zeta ~ 0.3) at low speed, and opens up at
    high damper speed so that impacts are not transmitted. In fractions of the per-corner heave
    critical damping at the wheel C_cr = 2 sqrt(k_eff m_corner) (29.85 kN s/m), at the wheel:

    * bump: 0.35 C_cr up to 0.15 m/s damper speed, then half that slope (0.175 C_cr);
    * rebound: 0.85 C_cr up to 0.20 m/s, then 0.4 of it (0.34 C_cr): rebound/bump 2.4 at low
      speed, 1.9 at high speed; low-speed mean 0.6 C_cr (between the linear ride 0.3 and
      handling 0.7 references), high-speed mean 0.26 C_cr.

    With MR0 = 0.69 (damper side = wheel side / MR0^2, C_cr/MR0^2 = 62.7 kN s/m): bump 21.9 /
    11.0 kN s/m, rebound 53.3 / 21.3 kN s/m; force at 1 m/s damper speed: bump 12.6 kN, rebound
    27.7 kN, inside the semi-active range's 13.2 ... 39.5 kN at that speed; outside the range are
    the softer bump blow-off (0.175 < 0.21 C_cr) and the firmer low-speed rebound (0.85 > 0.63
    C_cr, below 0.35 m/s). ``python -m hil compare|demo`` plots it against the semi-active range
    (damper_force_velocity.png)."""
    bump_low_Ns_per_m: float
    bump_high_Ns_per_m: float
    rebound_low_Ns_per_m: float
    rebound_high_Ns_per_m: float
    knee_bump_m_per_s: float = 0.15
    knee_rebound_m_per_s: float = 0.20

    @classmethod
    def for_vehicle(cls, critical_wheel_Ns_per_m: float, motion_ratio: float) -> "DegressivePassiveDamper":
        to_damper = 1.0 / (motion_ratio * motion_ratio)
        bump = 0.35 * critical_wheel_Ns_per_m * to_damper
        rebound = 0.85 * critical_wheel_Ns_per_m * to_damper
        return cls(bump, bump * 0.5, rebound, rebound * 0.4)

    def force(self, strut_velocity_m_per_s: float) -> float:
        """Force along the strut resisting compression (N) at strut velocity (compression +)."""
        v = strut_velocity_m_per_s
        if v >= 0.0:
            if v <= self.knee_bump_m_per_s:
                return self.bump_low_Ns_per_m * v
            return self.bump_low_Ns_per_m * self.knee_bump_m_per_s + self.bump_high_Ns_per_m * (v - self.knee_bump_m_per_s)
        if -v <= self.knee_rebound_m_per_s:
            return self.rebound_low_Ns_per_m * v
        return -(self.rebound_low_Ns_per_m * self.knee_rebound_m_per_s
                 + self.rebound_high_Ns_per_m * (-v - self.knee_rebound_m_per_s))


def _command_time(item) -> float:
    return item[0]


@dataclass(frozen=True)
class DriveProfile:
    """Start at rest, stand ``standstill_s``, accelerate at ``acceleration`` to ``speed``, keep it
    ``lead_s`` on flat ground, then the front axle reaches the track (x = 0), whose first
    ``ramp_m`` are the ramp from flat to the full profile. ``acceleration`` 0: at speed on the
    track's start from t = 0."""
    speed_m_per_s: float
    acceleration_m_per_s2: float
    lead_s: float
    wheelbase_m: float
    standstill_s: float = 0.0
    ramp_m: float = FADE_IN_M

    @property
    def accelerating_s(self) -> float:
        a, v = self.acceleration_m_per_s2, self.speed_m_per_s
        return v / a if a > 0.0 else 0.0

    @property
    def start_x_m(self) -> float:
        """The front axle's road position at t = 0 (the track starts at 0)."""
        a, v = self.acceleration_m_per_s2, self.speed_m_per_s
        if a <= 0.0:
            return 0.0
        return -(0.5 * v * v / a + v * self.lead_s)

    def time_at(self, x_front_m: float) -> float:
        """When the front axle reaches road position x (inf if never)."""
        a, v = self.acceleration_m_per_s2, self.speed_m_per_s
        distance = x_front_m - self.start_x_m
        if distance <= 0.0:
            return 0.0
        if a > 0.0:
            d_acc = 0.5 * v * v / a
            if distance <= d_acc:
                return self.standstill_s + math.sqrt(2.0 * distance / a)
            return self.standstill_s + self.accelerating_s + (distance - d_acc) / v if v > 0 else math.inf
        return distance / v if v > 0 else math.inf

    @property
    def track_reached_s(self) -> float:
        """The front axle at the start of the track."""
        return self.time_at(0.0)

    @property
    def on_track_s(self) -> float:
        """Both axles past the ramp: the whole vehicle on the full track profile."""
        return self.time_at(self.ramp_m + self.wheelbase_m)


def drive_profile(vehicle: VehicleParams, speed_kmh: float, start_at_rest: bool = True) -> DriveProfile:
    d = vehicle.drive
    return DriveProfile(float(speed_kmh) / 3.6, d.acceleration_m_per_s2 if start_at_rest else 0.0,
                        d.lead_s if start_at_rest else 0.0, vehicle.wheelbase_m,
                        d.standstill_s if start_at_rest else 0.0)


def actuator_natural_frequency_rad_s(bandwidth_hz: float) -> float:
    """omega_n of a critically damped 2nd order whose -3 dB point is ``bandwidth_hz``:
    |H(j w)| = wn^2 / (w^2 + wn^2) = 1/sqrt(2)  ->  w_3dB = wn sqrt(sqrt(2) - 1)."""
    return 2.0 * math.pi * bandwidth_hz / math.sqrt(math.sqrt(2.0) - 1.0)


class PlantRecorder:
    """Samples of the plant at ``sample_rate_hz`` (every ``every`` integration steps).

    Arrays (n samples): ``t``; ``heave_acc`` (m/s², CG), ``pitch_acc``, ``roll_acc`` (rad/s²);
    ``sf_cg``, ``sf_seat``, ``sf_imu`` (n, 3) specific force in body axes (m/s², gravity
    included); ``tire_force`` (n, 4) N; ``strut_defl`` (n, 4) m; ``end_stop_hit`` and
    ``lift_off`` (n, 4) bool; ``current_delivered`` (n, 4) A; and every channel of
    ``dynamics.REC_NAMES`` via ``channel(name)``. Constants: ``static_tire_load`` (4) N,
    ``free_stroke_bump``/``free_stroke_rebound`` (4) m.
    """

    def __init__(self, every: int, step_hz: float, static_tire_load, free_bump, free_rebound):
        self.every = every
        self.sample_rate_hz = step_hz / every if every else 0.0
        self.static_tire_load = np.asarray(static_tire_load, float)
        self.free_stroke_bump = np.asarray(free_bump, float)
        self.free_stroke_rebound = np.asarray(free_rebound, float)
        self._buffer = np.zeros((1024, dyn.N_REC))
        self.rows = 0

    def reserve(self, extra_rows: int) -> np.ndarray:
        need = self.rows + extra_rows
        if need > self._buffer.shape[0]:
            grown = np.zeros((max(need, 2 * self._buffer.shape[0]), dyn.N_REC))
            grown[: self.rows] = self._buffer[: self.rows]
            self._buffer = grown
        return self._buffer

    @property
    def data(self) -> np.ndarray:
        return self._buffer[: self.rows]

    def channel(self, name: str) -> np.ndarray:
        return self.data[:, dyn.REC[name]]

    def _block(self, prefix: str, names) -> np.ndarray:
        return np.stack([self.channel(f"{prefix}{n}") for n in names], axis=1)

    t = property(lambda self: self.channel("t"))
    heave_acc = property(lambda self: self.channel("zddot"))
    pitch_acc = property(lambda self: self.channel("thetaddot"))
    roll_acc = property(lambda self: self.channel("phiddot"))
    sf_cg = property(lambda self: self._block("sf_cg_", "xyz"))
    sf_seat = property(lambda self: self._block("sf_seat_", "xyz"))
    sf_imu = property(lambda self: self._block("sf_imu_", "xyz"))
    tire_force = property(lambda self: self._block("tire_force_", CORNERS))
    strut_defl = property(lambda self: self._block("strut_defl_", CORNERS))
    wheel_travel = property(lambda self: self._block("wheel_travel_", CORNERS))
    current_delivered = property(lambda self: self._block("current_delivered_", CORNERS))
    end_stop_force = property(lambda self: self._block("end_stop_force_", CORNERS))
    end_stop_hit = property(lambda self: self.end_stop_force != 0.0)
    lift_off = property(lambda self: self.tire_force <= 0.0)
    energy = property(lambda self: self.channel("energy"))

    def to_npz(self, path, **extra) -> None:
        arrays = {name: self.data[:, i] for i, name in enumerate(dyn.REC_NAMES)}
        np.savez_compressed(path, sample_rate_hz=self.sample_rate_hz, static_tire_load=self.static_tire_load,
                            free_stroke_bump=self.free_stroke_bump, free_stroke_rebound=self.free_stroke_rebound,
                            **arrays, **extra)


class VehiclePlant:
    """Full vehicle on a track. ``damper``: "semi-active" (the plant's own valve damper,
    ``plant_sim.damper``, currents from the controller through its drivers and valves),
    "passive" (the degressive real damper), "passive-ride" / "passive-handling" (linear, zeta
    0.3 / 0.7 of the heave critical damping at the wheel) or "none" (undamped, for modal checks).
    ``plant_damper``: the semi-active damper as built (default: ``plant_sim/data/damper.toml``);
    ``fixed_current_A``: its drivers hold this current from the start, whatever the bus says
    (a constant setting, the "best fixed" baseline)."""

    def __init__(self, vehicle: VehicleParams | str | Path, track: Track, speed_kmh: float | None = None,
                 seed: int = 0, damper: str = "semi-active", record_hz: float = 500.0,
                 mode_request: int = MODE_REQUEST_DEFAULT, command_timeout: bool = True,
                 record_energy: bool = False, start_at_rest: bool = True,
                 plant_damper: PlantDamper | None = None, fixed_current_A: float | None = None):
        if damper not in DAMPER_MODELS:
            raise ValueError(f"damper must be one of {DAMPER_MODELS}, not {damper!r}")
        if isinstance(vehicle, (str, Path)):
            vehicle = load_vehicle(vehicle)
        if not isinstance(vehicle, VehicleParams):
            raise TypeError("VehiclePlant takes the vehicle as built (plant_sim.params.load_vehicle, or a "
                            f"preset name), not {type(vehicle).__name__}")
        # The tire sees the road through its own contact patch: the vehicle's contact length
        # decides the enveloping, whatever length the track was made with.
        track = track.enveloped(vehicle.suspension.tire_contact_length_m)
        self.vehicle, self.track, self.damper_model = vehicle, track, damper
        self.speed_kmh = track.speed_kmh if speed_kmh is None else float(speed_kmh)
        self.seed = int(seed)
        self.mode_request = int(mode_request)
        self.command_timeout = command_timeout
        v, s, d, sens = vehicle.vehicle, vehicle.suspension, vehicle.damper, vehicle.sensors
        self.drive = drive_profile(vehicle, self.speed_kmh, start_at_rest)
        self.step_s = 1.0 / sens.step_hz
        self.tables = build_tables(vehicle.geometry)
        front, rear = self.tables
        self.tc_design = np.array([front.tc_design, rear.tc_design])
        x_f, x_r = front.tc_design[0], rear.tc_design[0]
        wheelbase = x_f - x_r
        g = v.gravity_m_per_s2
        # The springs are preloaded so that a body of the preload mass rests at the design
        # position (moment balance about the CG); a heavier one sags.
        m_pre = vehicle.spring_preload_mass_kg()
        spring_load = (m_pre * g * (-x_r) / wheelbase / 2.0, m_pre * g * x_f / wheelbase / 2.0)
        wheel_mass = (v.mass_wheel_front_kg, v.mass_wheel_rear_kg)
        mr_design = tuple(evaluate(t, Q_S, 0.0)[1] for t in self.tables)
        k_wheel = (s.spring_rate_wheel_front_N_per_m, s.spring_rate_wheel_rear_N_per_m)
        k_strut = tuple(k / (mr * mr) for k, mr in zip(k_wheel, mr_design))
        spring_preload = tuple(f / (ks * mr) for f, ks, mr in zip(spring_load, k_strut, mr_design))
        tire_static = vehicle.design_tire_loads_N()
        self.static_tire_load = np.array([tire_static[0], tire_static[0], tire_static[1], tire_static[1]])
        self.plant_damper = load_plant_damper() if plant_damper is None else plant_damper
        pdamp = self.plant_damper
        tire_deflection = vehicle.tire_design_deflections_m()
        mr0 = d.motion_ratio
        kt = s.tire_stiffness_N_per_m
        # The passive dampers are parts tuned for the design vehicle (preload mass, the tire rate
        # its free radius was sized with), so a payload or softer tires do not retune them.
        kt_design = vehicle.design_tire_loads_N(m_pre)[0] / tire_deflection[0]
        k_eff = k_wheel[0] * kt_design / (k_wheel[0] + kt_design)
        corner_mass = spring_load[0] / g
        self.critical_damping_wheel = 2.0 * math.sqrt(k_eff * corner_mass)
        self.passive_damper = DegressivePassiveDamper.for_vehicle(self.critical_damping_wheel, mr0)
        zeta = {"passive-ride": ZETA_PASSIVE_RIDE, "passive-handling": ZETA_PASSIVE_HANDLING}.get(damper, 0.0)
        mode = {"semi-active": dyn.DAMPER_SEMI, "passive": dyn.DAMPER_DEGRESSIVE, "passive-ride": dyn.DAMPER_LINEAR,
                "passive-handling": dyn.DAMPER_LINEAR, "none": dyn.DAMPER_NONE}[damper]
        P = np.zeros(dyn.N_PARAMS)
        P[dyn.P_MASS], P[dyn.P_G] = v.mass_body_kg, g
        P[dyn.P_MW_F], P[dyn.P_MW_R] = wheel_mass
        P[dyn.P_IXX], P[dyn.P_IYY] = v.inertia_xx_kg_m2, v.inertia_yy_kg_m2
        P[dyn.P_KS_F], P[dyn.P_KS_R] = k_strut
        P[dyn.P_SPRE_F], P[dyn.P_SPRE_R] = spring_preload
        P[dyn.P_KT], P[dyn.P_CT] = kt, s.tire_damping_Ns_per_m
        P[dyn.P_KSTOP], P[dyn.P_PSTOP] = s.end_stop_stiffness_N_per_m, s.end_stop_progression_per_m
        P[dyn.P_WBUMP_F], P[dyn.P_WREB_F] = front.travel_at_bump_stop, front.travel_at_rebound_stop
        P[dyn.P_WBUMP_R], P[dyn.P_WREB_R] = rear.travel_at_bump_stop, rear.travel_at_rebound_stop
        P[dyn.P_KARB_F], P[dyn.P_KARB_R] = s.anti_roll_bar_rate_front_N_per_m, s.anti_roll_bar_rate_rear_N_per_m
        P[dyn.P_TDEF_F], P[dyn.P_TDEF_R] = tire_deflection
        P[dyn.P_SPEED] = self.speed_kmh / 3.6
        P[dyn.P_REAR_DELAY_X] = wheelbase
        P[dyn.P_DAMPER_MODE] = mode
        P[dyn.P_C_LIN] = zeta * self.critical_damping_wheel / (mr0 * mr0)
        P[dyn.P_WN] = pdamp.valve_natural_frequency_rad_s
        P[dyn.P_MR0] = mr0
        pd = self.passive_damper
        P[dyn.P_CB_LO], P[dyn.P_CB_HI] = pd.bump_low_Ns_per_m, pd.bump_high_Ns_per_m
        P[dyn.P_CR_LO], P[dyn.P_CR_HI] = pd.rebound_low_Ns_per_m, pd.rebound_high_Ns_per_m
        P[dyn.P_VK_B], P[dyn.P_VK_R] = pd.knee_bump_m_per_s, pd.knee_rebound_m_per_s
        P[dyn.P_REC_ENERGY] = 1.0 if record_energy else 0.0
        P[dyn.P_TRACK_X0], P[dyn.P_TRACK_DX] = track._x0, track._dx
        P[dyn.P_TC0:dyn.P_TC0 + 6] = self.tc_design.ravel()
        P[dyn.P_IMU:dyn.P_IMU + 3] = v.imu_position_m
        P[dyn.P_SEAT:dyn.P_SEAT + 3] = v.seat_position_m
        P[dyn.P_DAMPER_SCALE] = d.force_scale
        P[dyn.P_ACCEL] = self.drive.acceleration_m_per_s2
        P[dyn.P_X_START] = self.drive.start_x_m
        P[dyn.P_STANDSTILL] = self.drive.standstill_s
        self._kin, grids = pack_for_kernel(self.tables)
        for axle, (lo, hi, inv_step, n_int) in enumerate(grids):
            P[dyn.P_KIN_LO + axle], P[dyn.P_KIN_HI + axle] = lo, hi
            P[dyn.P_KIN_INV_STEP + axle], P[dyn.P_KIN_N_INT + axle] = inv_step, n_int
        self.params = P
        self._damper_params = pdamp.params()
        self._road = np.ascontiguousarray(np.stack([track._z, track._dz]))
        self._current_min_A = float(pdamp.current_min_A)
        self._current_max_A = float(pdamp.current_max_A)
        start_A = float(pdamp.deenergised_current_A)
        if fixed_current_A is not None:
            if not self._current_min_A <= fixed_current_A <= self._current_max_A:
                raise ValueError(f"fixed current {fixed_current_A} A is outside the drivers' range "
                                 f"[{self._current_min_A}, {self._current_max_A}] A")
            start_A = float(fixed_current_A)
            self.command_timeout = False
        self.fixed_current_A = fixed_current_A
        self.state = np.zeros(dyn.N_STATE)
        self.state[14:18] = start_A
        self.steps = 0
        self._current_command = np.full(4, start_A)
        self._current_command_values = (start_A,) * 4
        self._deenergised = (float(pdamp.deenergised_current_A),) * 4
        self._hold_s = float(pdamp.command_hold_s)
        self._dead_time_s = float(pdamp.dead_time_s)
        self._pending: list[tuple[float, tuple[float, float, float, float]]] = []
        self._last_command_s: float | None = None
        geo = vehicle.geometry
        self.recorder = PlantRecorder(max(1, int(round(sens.step_hz / record_hz))) if record_hz > 0 else 0, sens.step_hz,
                                      self.static_tire_load,
                                      [geo.front.free_stroke_bump_m] * 2 + [geo.rear.free_stroke_bump_m] * 2,
                                      [geo.front.free_stroke_rebound_m] * 2 + [geo.rear.free_stroke_rebound_m] * 2)
        # Bus side: the vehicle's encoder (alive counters), the drivers' E2E check of commands.
        self._encoder = codec.VehicleEncoder()
        self._e2e = codec.CommandCheck()
        self._sensor_constants = None
        self.stats = {"damper_cmd_accepted": 0, "damper_cmd_discarded": 0, "frames_sent": 0,
                      "driver_timeouts": []}
        seq = np.random.SeedSequence(self.seed)
        self._noise = np.random.default_rng(seq.spawn(1)[0])
        self._diag = np.zeros(dyn.N_DIAG)
        self._xdot = np.zeros(dyn.N_STATE)
        self._final = np.zeros(dyn.N_FINAL)
        self._work = dyn.new_work()
        self._final_at_step = -1
        self.settle_to_equilibrium()

    def settle_to_equilibrium(self) -> None:
        """Puts the vehicle at rest in its static equilibrium on flat ground (wheels, body, dampers
        de-energised): the design position when the springs and tires are set for this vehicle,
        its sagged position otherwise. Solved on the plant's own equations (scipy root)."""
        x = self.state
        x[dyn.N_Q:2 * dyn.N_Q] = 0.0
        x[18:dyn.N_STATE] = 0.0     # current rates and valve forces: nothing flows at rest
        xdot = np.zeros(dyn.N_STATE)
        diag = np.zeros(dyn.N_DIAG)
        P, kin, damper_params, _ = self._kernel_args()
        at_rest = P.copy()
        at_rest[dyn.P_ACCEL] = 0.0     # standing, not yet driving off
        flat = np.zeros_like(self._road)

        def acceleration(q):
            trial = x.copy()
            trial[:dyn.N_Q] = q
            dyn.derivative(0.0, trial, xdot, at_rest, kin, damper_params, flat, self._current_command, diag)
            return xdot[dyn.N_Q:2 * dyn.N_Q].copy()

        if np.max(np.abs(acceleration(x[:dyn.N_Q]))) <= EQUILIBRIUM_TOLERANCE:
            return
        sol = scipy.optimize.root(acceleration, x[:dyn.N_Q].copy(), method="hybr", tol=1e-13)
        if np.max(np.abs(acceleration(sol.x))) > 1e-6:
            raise ValueError(f"vehicle {self.vehicle.name!r} has no static equilibrium on flat ground: {sol.message}")
        x[:dyn.N_Q] = sol.x
        self._final_at_step = -1

    # ----------------------------------------------------------------------------------------
    @property
    def time_s(self) -> float:
        return self.steps * self.step_s

    @property
    def commanded_currents_A(self) -> tuple[float, float, float, float]:
        """The current command in force at the damper drivers now (A, fl fr rl rr; the
        de-energised current after a driver timeout)."""
        return self._current_command_values

    def _kernel_args(self):
        """(P, kin, damper_table, road): the arrays every kernel entry point takes."""
        return self.params, self._kin, self._damper_params, self._road

    def apply_currents(self, currents_A, t_s: float) -> None:
        """Commanded currents (A, fl fr rl rr) reaching the damper drivers at t_s; they act from
        the first integration step at or after t_s plus the valve's dead time, through the valve
        dynamics. Without a new command for the drivers' ``command_hold_s`` they de-energise.
        Ignored when the drivers hold a fixed current."""
        if self.fixed_current_A is not None:
            return
        lo, hi = self._current_min_A, self._current_max_A
        a, b, c, d = cmd = tuple(map(float, currents_A))
        if not (lo <= a <= hi and lo <= b <= hi and lo <= c <= hi and lo <= d <= hi):
            cmd = tuple(min(max(i, lo), hi) for i in cmd)   # (NaN stays NaN, as with np.clip)
        item = (float(t_s), cmd)
        pending = self._pending
        # Commands normally arrive in time order; equal times keep their arrival order.
        if pending and pending[-1][0] > item[0]:
            bisect.insort_right(pending, item, key=_command_time)
        else:
            pending.append(item)

    def _command_schedule(self, t_end: float) -> tuple[np.ndarray, np.ndarray, list]:
        """Command switching times at the valves within [now, t_end] including the driver's hold
        timeout, the currents from each (array) and the same currents as tuples. The drivers
        decide on arrival times; what they decide reaches the valves a dead time later."""
        hold, off, timeout = self._hold_s, self._deenergised, self.command_timeout
        dead = self._dead_time_s
        t_end -= dead
        times, values = [-math.inf], [self._current_command_values]
        pending = self._pending
        n_due = 0
        last = self._last_command_s
        for t_cmd, cmd in pending:
            if t_cmd > t_end:
                break
            n_due += 1
            if timeout and last is not None and t_cmd > last + hold:
                times.append(last + hold + dead)
                values.append(off)
                self._note_driver_timeout(last)
            times.append(t_cmd + dead)
            values.append(cmd)
            last = t_cmd
        if timeout and last is not None and last + hold <= t_end:
            times.append(last + hold + dead)
            values.append(off)
            self._note_driver_timeout(last)
            last = None   # de-energised: nothing more to time out until the next command
        self._last_command_s = last
        del pending[:n_due]
        return np.array(times), np.array(values), values

    def _note_driver_timeout(self, last_command_s: float) -> None:
        """The drivers de-energised at last_command_s + hold: kept as (last command, off) for the
        fault reports (a lost controller shows here, not on the bus)."""
        self.stats["driver_timeouts"].append((round(last_command_s, 9), round(last_command_s + self._hold_s, 9)))

    def advance(self, t_end_s: float) -> None:
        """Integrate with the fixed step up to the last step boundary <= t_end_s."""
        step = self.step_s
        n_target = int(math.floor(t_end_s / step + 1e-9))
        n = n_target - self.steps
        if n <= 0:
            return
        times, values, value_tuples = self._command_schedule(n_target * step)
        rec = self.recorder
        every = rec.every
        buffer = rec.reserve(n // every + 1 if every else 0)
        rows, index = dyn.integrate(self.state, self.steps * step, n, step, self.params, self._kin,
                                    self._damper_params, self._road, times, values, 0, buffer, rec.rows, every,
                                    self.steps, self._final, self._work)
        rec.rows = rows
        self._current_command = values[index]
        self._current_command_values = value_tuples[index]
        self.steps = n_target
        self._final_at_step = n_target

    # ----------------------------------------------------------------------------------------
    def evaluate_now(self) -> tuple[np.ndarray, np.ndarray]:
        """(xdot, diagnostics) at the current state."""
        args = self._kernel_args()
        dyn.derivative(self.time_s, self.state, self._xdot, *args, self._current_command, self._diag)
        return self._xdot, self._diag

    def total_energy(self) -> float:
        return float(dyn.energy(self.state, self.params, self._kin, self._road, self.time_s))

    def _true_sensor_vector(self) -> np.ndarray:
        """Noise-free sensor values at the current state: strut deflections (4, m), specific
        force at the IMU (3, m/s²), body rates (3, rad/s)."""
        if self._final_at_step != self.steps:
            xdot, diag = self.evaluate_now()
            self._final[:dyn.N_STATE] = xdot
            self._final[dyn.N_STATE:dyn.N_STATE + dyn.N_DIAG] = diag
            dyn.specific_force_at(self.params, dyn.P_IMU, self.state, xdot, diag, self._final,
                                  dyn.N_STATE + dyn.N_DIAG)
            self._final_at_step = self.steps
        x = self.state
        f = self._final
        out = np.empty(N_SENSOR_VALUES)
        out[0:4] = f[dyn.N_STATE + dyn.D_DEFL:dyn.N_STATE + dyn.D_DEFL + 4]
        out[4:7] = f[dyn.N_STATE + dyn.N_DIAG:]
        out[7], out[8], out[9] = x[8], x[9] * math.cos(x[1]), -x[9] * math.sin(x[1])
        return out

    def true_sensors(self) -> dict[str, np.ndarray]:
        """Noise-free sensor values at the current state (SI units)."""
        v = self._true_sensor_vector()
        return {"strut_defl_m": v[0:4].copy(), "accel_m_per_s2": v[4:7].copy(), "rate_rad_per_s": v[7:10].copy()}

    def _sensor_model(self):
        """Per sensor value (``_true_sensor_vector`` order, strut in mm): scale from SI, bias,
        noise sigma, DBC range (a sensor clips at the end of its range rather than wrapping)."""
        if self._sensor_constants is None:
            pc = self.vehicle.sensors
            scale = np.array([1e3] * 4 + [1.0] * 6)
            bias = np.array([0.0] * 4 + list(pc.accel_bias_m_per_s2) + list(pc.gyro_bias_rad_per_s))
            # Noise is drawn per sensor group in frame order, only for groups with noise (the
            # same stream as one normal() call per group: Generator.normal is scale * z).
            sigma = [pc.strut_noise_mm] * 4 + [pc.accel_noise_m_per_s2] * 3 + [pc.gyro_noise_rad_per_s] * 3
            noisy = np.array([k for k, s in enumerate(sigma) if s], dtype=np.intp)
            ranges = {}
            for name, _ in SENSOR_FRAMES:
                ranges.update({s.name: (s.minimum, s.maximum) for s in codec.database().get_message_by_name(name).signals})
            names = [n for _, frame_names in SENSOR_FRAMES for n in frame_names]
            lo = np.array([ranges[n][0] for n in names], float)
            hi = np.array([ranges[n][1] for n in names], float)
            self._sensor_constants = (scale, bias, noisy, np.array(sigma)[noisy], lo, hi)
        return self._sensor_constants

    def sensor_frames(self, t_cycle_start: float) -> list[can.Message]:
        """The vehicle's sensor frames of the cycle starting at t_cycle_start: the plant is first
        advanced to the sampling instant t_cycle_start + plant.sensor_phase_s; STRUT_POS, IMU_ACCEL,
        IMU_RATE then follow back to back (FRAME_SPACING_S), SUSP_MODE_REQ every 10th cycle."""
        t_sample = t_cycle_start + self.vehicle.sensors.sensor_phase_s
        self.advance(t_sample)
        scale, bias, noisy, sigma, lo, hi = self._sensor_model()
        measured = self._true_sensor_vector() * scale + bias
        if len(noisy):
            measured[noisy] += self._noise.standard_normal(len(noisy)) * sigma
        values = np.minimum(np.maximum(measured, lo), hi).tolist()
        frames = [(name, dict(zip(names, values[start:start + len(names)])))
                  for (name, names), start in zip(SENSOR_FRAMES, SENSOR_FRAME_STARTS)]
        cycle = int(round(t_cycle_start / SENSOR_PERIOD_S))
        if cycle % MODE_REQ_EVERY == 0:
            frames.append(("SUSP_MODE_REQ", {"ModeReq": self.mode_request}))
        out = []
        for k, (name, signals) in enumerate(frames):
            frame_id, data = self._encoder.encode(name, signals)
            out.append(can.Message(arbitration_id=frame_id, data=data, is_extended_id=False,
                                   timestamp=t_sample + k * FRAME_SPACING_S))
        self.stats["frames_sent"] += len(out)
        return out

    def on_frame(self, msg: can.Message, t_s: float | None = None) -> bool:
        """A frame from the bus. DAMPER_CMD is E2E-checked and decoded; a bad one is discarded and
        counted as a real driver would. The command acts from ``t_s`` (simulation time; default
        the frame's timestamp, which must then be in simulation time). Returns True when a
        command was accepted."""
        if msg.arbitration_id != DAMPER_CMD or msg.is_error_frame or msg.is_remote_frame:
            return False
        if not self._e2e.check(msg.arbitration_id, bytes(msg.data)):
            self.stats["damper_cmd_discarded"] += 1
            return False
        values = codec.decode(msg.arbitration_id, bytes(msg.data))
        currents = [values[f"Current_{c.upper()}"] for c in CORNERS]
        self.stats["damper_cmd_accepted"] += 1
        self.apply_currents(currents, float(msg.timestamp) if t_s is None else float(t_s))
        return True

    @property
    def e2e_counters(self) -> codec.CommandCheck:
        return self._e2e
