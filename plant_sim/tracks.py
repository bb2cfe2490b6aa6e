"""Test tracks of THEORY.md §8 as road profiles z(x) per wheel track (left, right).

Every track is a pure function of the distance travelled x (m) along the road: the front axle
reads ``profile(x)``, the rear axle the same profile ``wheelbase`` later (the vehicle does the
delay). Random tracks are synthesised from the seed alone (numpy Generator), so a seed reproduces
the road bit for bit. Every profile is exactly zero for x <= 0 and fades in smoothly (raised
cosine over ``FADE_IN_M``) so the vehicle starts at its static equilibrium on a flat road.

Tire enveloping: a tire does not follow the road at one point. Its footprint bridges waves of
the order of its contact length, so the road input it transmits to the wheel is an *effective*
profile. The plant sees ``Track.enveloped(L)``, the fixed-footprint moving average of the road over
the contact length L (``suspension.tire_contact_length_m``): the simplest of the enveloping
models for ride studies over short unevenness (Pacejka, *Tire and Vehicle Dynamics*, ch. 10, the
effective road height; the two-point follower and Schmeitz's tandem elliptical cams are its
refinements, which also shape the response to single steps). A sinusoid of wavelength λ passes
with gain |sin(π L / λ) / (π L / λ)|: long waves unchanged (0.98 at λ = 10 L), zero at λ = L. The
rear axle reads the same effective profile one wheelbase later (the vehicle does the delay).
``make_track`` applies the nominal vehicle's contact length unless told otherwise.

ISO 5008's smooth and rough tracks are not public: they are synthesised as ISO 8608 random roads
(displacement PSD G(n) = G(n0) (n / n0)^-2, n0 = 0.1 cycle/m) of a stated class, with a
frequency-dependent left/right coherence (long waves common to both tracks, short ones
independent), as is usual for two-track road models.
"""
from __future__ import annotations

import functools
import hashlib
import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

FADE_IN_M = 8.0
# Wheelbase the natural-frequency tracks are designed for (THEORY.md §8: l = 3 m).
_NF_WHEELBASE_M = 3.0

# ISO 8608 class geometric-mean displacement PSD at n0 = 0.1 cycle/m (m^3), A ... H.
ISO8608_GD_N0 = {c: 16e-6 * 4.0 ** k for k, c in enumerate("ABCDEFGH")}
ISO8608_N0 = 0.1
# Spatial band synthesised: 0.01 ... 10 cycle/m (100 m ... 0.1 m wavelength); shorter waves are
# filtered by the tire contact patch, longer ones are far below the body modes at these speeds.
_N_MIN, _N_MAX = 0.01, 10.0
_GRID_DX_M = 0.02
# Left/right coherence gamma(n) = exp(-n / n_c): waves longer than ~10 m are common to both
# tracks, waves shorter than the track width (2.4 m) essentially independent.
COHERENCE_N_C = 0.15


@dataclass(frozen=True)
class TrackSpec:
    name: str
    default_speed_kmh: float
    description: str
    length_m: float
    builder: Callable[["TrackSpec", np.random.Generator], tuple[np.ndarray, np.ndarray, float]] = field(repr=False)
    # Name of the random stream (with the seed): the ISO 8608 classes share one, so for a seed
    # they are the same road scaled by 2 per class.
    stream: str = ""


def envelope_profile(z: np.ndarray, dx: float, contact_length_m: float) -> np.ndarray:
    """Moving average over the tire contact length of a profile sampled every ``dx`` (last axis).

    Each grid sample stands for the cell [x - dx/2, x + dx/2]; the window [x - L/2, x + L/2]
    weighs every cell by its overlap with it (fractional end cells), so any L, not only odd
    multiples of dx, is represented, and the weights sum to one (a constant passes unchanged).
    Before the start the road is flat at its first value, past the end it is held at its last
    (as ``Track.profile`` evaluates it). L <= 0 returns the profile unchanged (point contact).
    """
    z = np.asarray(z, float)
    if contact_length_m <= 0.0:
        return z.copy()
    half = 0.5 * contact_length_m / dx          # half window in samples
    m = int(math.ceil(half - 0.5))               # outermost tap touched by the window
    offsets = np.arange(-m, m + 1, dtype=float)
    weights = np.clip(np.minimum(offsets + 0.5, half) - np.maximum(offsets - 0.5, -half), 0.0, None)
    weights /= weights.sum()
    pad = [(0, 0)] * (z.ndim - 1) + [(m, m)]
    padded = np.pad(z, pad, mode="edge")
    out = np.zeros_like(z)
    n = z.shape[-1]
    for j, w in enumerate(weights):
        out += w * padded[..., j:j + n]
    return out


class Track:
    """A sampled two-track profile with C1-smooth (cubic Hermite) evaluation.

    ``contact_length_m`` is the tire enveloping applied to the road (0: the road itself); the
    unfiltered road is kept so ``enveloped`` always filters the road, never an already filtered
    profile."""

    def __init__(self, name: str, x0: float, dx: float, left: np.ndarray, right: np.ndarray,
                 length_m: float, speed_kmh: float, description: str, contact_length_m: float = 0.0):
        self.name, self.description = name, description
        self.length_m = float(length_m)
        self.speed_kmh = float(speed_kmh)
        self._x0, self._dx = float(x0), float(dx)
        self._road_z = np.stack([np.asarray(left, float), np.asarray(right, float)])
        self.contact_length_m = max(0.0, float(contact_length_m))
        self._z = envelope_profile(self._road_z, self._dx, self.contact_length_m)
        # Slopes by central differences (one-sided at the ends) for the Hermite interpolant.
        self._dz = np.gradient(self._z, self._dx, axis=1)

    def enveloped(self, contact_length_m: float) -> "Track":
        """The effective profile a tire with this contact length transmits (see the module
        docstring); ``self`` when that is already this track's enveloping."""
        if max(0.0, float(contact_length_m)) == self.contact_length_m:
            return self
        return Track(self.name, self._x0, self._dx, self._road_z[0], self._road_z[1], self.length_m,
                     self.speed_kmh, self.description, contact_length_m)

    def road_profile(self, x_m) -> tuple[np.ndarray, np.ndarray]:
        """The road itself (before the tire's enveloping), linear between samples."""
        x = np.asarray(x_m, float)
        grid = self._x0 + self._dx * np.arange(self._road_z.shape[1])
        out = [np.where(x <= self._x0, 0.0, np.interp(x, grid, z)) for z in self._road_z]
        return out[0], out[1]

    @property
    def speed_m_per_s(self) -> float:
        return self.speed_kmh / 3.6

    def default_duration_s(self, speed_kmh: float | None = None) -> float:
        """Time for the whole track to pass under both axles (rear axle 3 m behind)."""
        v = (self.speed_kmh if speed_kmh is None else speed_kmh) / 3.6
        return (self.length_m + _NF_WHEELBASE_M) / v

    def _locate(self, x: np.ndarray):
        u = (np.asarray(x, float) - self._x0) / self._dx
        n = self._z.shape[1]
        k = np.clip(np.floor(u).astype(np.int64), 0, n - 2)
        t = np.clip(u - k, 0.0, 1.0)
        return k, t

    def profile(self, x_m) -> tuple[np.ndarray, np.ndarray]:
        """(z_left, z_right) in m at road distance x (scalar or array). Zero before the start,
        and held flat past the end."""
        k, t = self._locate(x_m)
        h00 = (1 + 2 * t) * (1 - t) ** 2
        h10 = t * (1 - t) ** 2
        h01 = t * t * (3 - 2 * t)
        h11 = t * t * (t - 1)
        z, dz, d = self._z, self._dz, self._dx
        out = h00 * z[:, k] + h10 * d * dz[:, k] + h01 * z[:, k + 1] + h11 * d * dz[:, k + 1]
        before = np.asarray(x_m) <= self._x0
        out = np.where(before, 0.0, out)
        return out[0], out[1]

    def dprofile(self, x_m) -> tuple[np.ndarray, np.ndarray]:
        """(dz_left/dx, dz_right/dx): the road slope; vertical road speed = slope x vehicle speed."""
        k, t = self._locate(x_m)
        d = self._dx
        g00 = 6 * t * t - 6 * t
        g10 = 3 * t * t - 4 * t + 1
        g01 = -g00
        g11 = 3 * t * t - 2 * t
        z, dz = self._z, self._dz
        out = (g00 * z[:, k] + g01 * z[:, k + 1]) / d + g10 * dz[:, k] + g11 * dz[:, k + 1]
        u = (np.asarray(x_m, float) - self._x0) / d
        outside = (u <= 0.0) | (u >= z.shape[1] - 1)
        out = np.where(outside, 0.0, out)
        return out[0], out[1]


def _grid(length_m: float) -> np.ndarray:
    n = int(math.ceil(length_m / _GRID_DX_M)) + 1
    return np.arange(n) * _GRID_DX_M


def _fade(x: np.ndarray) -> np.ndarray:
    """Raised-cosine fade-in: 0 with zero slope at x = 0, 1 from FADE_IN_M on."""
    u = np.clip(x / FADE_IN_M, 0.0, 1.0)
    return 0.5 - 0.5 * np.cos(math.pi * u)


def iso8608_pair(gd_n0: float, length_m: float, rng: np.random.Generator,
                 coherence_n_c: float = COHERENCE_N_C) -> tuple[np.ndarray, np.ndarray]:
    """Two-track ISO 8608 road by harmonic superposition (inverse FFT) on the track grid.

    Each spatial frequency n_k gets amplitude sqrt(2 G(n_k) dn) and a random phase; the right
    track shares the left's phase component with weight gamma(n) and adds an independent one with
    weight sqrt(1 - gamma^2), so its PSD is the same and the coherence is gamma^2.
    """
    x = _grid(length_m)
    n_fft = 1 << int(math.ceil(math.log2(len(x))))
    dn = 1.0 / (n_fft * _GRID_DX_M)
    n = np.arange(n_fft // 2 + 1) * dn
    band = (n >= _N_MIN) & (n <= _N_MAX)
    psd = np.zeros_like(n)
    psd[band] = gd_n0 * (n[band] / ISO8608_N0) ** -2.0
    amp = np.sqrt(2.0 * psd * dn)
    phase_common = rng.uniform(0.0, 2 * math.pi, n.size)
    phase_own = rng.uniform(0.0, 2 * math.pi, n.size)
    gamma = np.exp(-n / coherence_n_c)
    left_c = amp * np.exp(1j * phase_common)
    right_c = amp * (gamma * np.exp(1j * phase_common) + np.sqrt(1 - gamma ** 2) * np.exp(1j * phase_own))
    # irfft of c_k * N / 2 gives sum_k |c_k| cos(2 pi n_k x + phase_k)
    left = np.fft.irfft(left_c * n_fft / 2.0, n_fft)[: len(x)]
    right = np.fft.irfft(right_c * n_fft / 2.0, n_fft)[: len(x)]
    fade = _fade(x)
    return (left - left[0]) * fade, (right - right[0]) * fade


def iso8608_upper_limit(cls: str) -> float:
    """Upper limit of an ISO 8608 class's G(n0): a class spans a factor 4 around its geometric
    mean (half to twice it); the upper limit of a class is the lower limit of the next."""
    return 2.0 * ISO8608_GD_N0[cls]


def _iso_builder(cls: str, gd_n0: float | None = None):
    gd = ISO8608_GD_N0[cls] if gd_n0 is None else gd_n0

    def build(spec: TrackSpec, rng: np.random.Generator):
        left, right = iso8608_pair(gd, spec.length_m, rng)
        return left, right, _GRID_DX_M
    return build


# Washboard [T §8]: f_k = 2^(k/3) * 0.25 Hz, k = 0..15 (0.25 ... 8 Hz) at 10 km/h.
WASHBOARD_F0_HZ = 0.25
WASHBOARD_COUNT = 16
WASHBOARD_SPEED_KMH = 10.0
# Each sinusoid has the same vertical road velocity amplitude (A_k = V / (2 pi f_k)), so no band
# dominates the excitation: 8 mm at 1 Hz, 32 mm at 0.25 Hz, 1 mm at 8 Hz.
WASHBOARD_AMPLITUDE_AT_1HZ_M = 0.008


def _washboard_builder(antisymmetric: bool):
    def build(spec: TrackSpec, rng: np.random.Generator):
        x = _grid(spec.length_m)
        v = WASHBOARD_SPEED_KMH / 3.6
        phases = rng.uniform(0.0, 2 * math.pi, WASHBOARD_COUNT)
        left = np.zeros_like(x)
        right = np.zeros_like(x)
        for k in range(WASHBOARD_COUNT):
            f = WASHBOARD_F0_HZ * 2.0 ** (k / 3.0)
            amp = WASHBOARD_AMPLITUDE_AT_1HZ_M / f
            wavenumber = 2 * math.pi * f / v
            left += amp * np.sin(wavenumber * x + phases[k])
            right += amp * np.sin(wavenumber * x + phases[k] + (math.pi if antisymmetric else 0.0))
        fade = _fade(x)
        return (left - left[0]) * fade, (right - right[0]) * fade, _GRID_DX_M
    return build


@dataclass(frozen=True)
class NaturalFrequencyTrack:
    frequency_hz: float
    wavelength_m: float
    amplitude_m: float
    antisymmetric: bool

    @property
    def speed_kmh(self) -> float:
        return self.frequency_hz * self.wavelength_m * 3.6


# THEORY.md §8 table; amplitudes are ours, set so the passive heave r.m.s. on the heave and
# wheel-hop tracks is of the order of [T]'s (0.30 and 2.65 m/s²): heave 6 mm; pitch and roll
# 15 mm; wheel hop 14 mm (its 0.5 m wavelength is still far longer than the tire contact).
NF_TRACKS = {
    "nf-heave": NaturalFrequencyTrack(0.94, 3.0, 0.006, False),
    "nf-pitch": NaturalFrequencyTrack(0.87, 2.0, 0.015, False),
    "nf-roll": NaturalFrequencyTrack(1.33, 3.0, 0.015, True),
    "nf-wheelhop": NaturalFrequencyTrack(8.95, 0.5, 0.014, False),
}


def _nf_builder(nf: NaturalFrequencyTrack):
    def build(spec: TrackSpec, rng: np.random.Generator):
        x = _grid(spec.length_m)
        wave = nf.amplitude_m * np.sin(2 * math.pi * x / nf.wavelength_m) * _fade(x)
        return wave, (-wave if nf.antisymmetric else wave.copy()), _GRID_DX_M
    return build


# Single obstacle [T §8] at 8 km/h: a (1 - cos) bump 150 mm high and 0.75 m long, 10 m after the
# start, on both tracks (sym) or on the left track only (asym).
BUMP_HEIGHT_M = 0.15
BUMP_LENGTH_M = 0.75
BUMP_START_M = 10.0


def _bump_builder(both: bool):
    def build(spec: TrackSpec, rng: np.random.Generator):
        x = _grid(spec.length_m)
        u = (x - BUMP_START_M) / BUMP_LENGTH_M
        inside = (u >= 0.0) & (u <= 1.0)
        bump = np.where(inside, 0.5 * BUMP_HEIGHT_M * (1 - np.cos(2 * math.pi * np.clip(u, 0, 1))), 0.0)
        return bump, (bump.copy() if both else np.zeros_like(bump)), _GRID_DX_M
    return build


# ISO 5008 stand-ins (the standard's profiles are not public): ISO 8608 roads, waviness w = 2
# (the standard's default), at the UPPER LIMIT of a class, chosen so that the passive vehicle's
# heave r.m.s. on both of the reference's speeds is of the order of [T]'s table 5 (measured values
# in plant_sim/PARAMETERS.md). ISO 5008's rough track is a severe test track on which the
# reference's passive vehicle lifts a wheel at 10 km/h: the upper limit of class F (very poor,
# the worst of the unpaved roads) reproduces 5 km/h and lift-off at 10 km/h; the class means
# F and G bracket it (F: 2.5x too smooth at 10 km/h without lift-off, G: end-stop contact on
# most waves). The smooth track is the upper limit of class D (poor).
ISO_SMOOTH_CLASS = "D"
ISO_ROUGH_CLASS = "F"
ISO_SMOOTH_GD_N0 = iso8608_upper_limit(ISO_SMOOTH_CLASS)
ISO_ROUGH_GD_N0 = iso8608_upper_limit(ISO_ROUGH_CLASS)


def _specs() -> dict[str, TrackSpec]:
    specs = [
        TrackSpec("iso-smooth", 10.0, "ISO 5008 smooth-track stand-in (not the standard's profile): ISO 8608 "
                  f"class {ISO_SMOOTH_CLASS} at its upper limit, G(0.1/m) = {ISO_SMOOTH_GD_N0 * 1e6:.0f}e-6 m^3, "
                  "w = 2, 200 m, left/right coherence exp(-n/0.15)", 200.0,
                  _iso_builder(ISO_SMOOTH_CLASS, ISO_SMOOTH_GD_N0)),
        TrackSpec("iso-rough", 10.0, "ISO 5008 rough-track stand-in (not the standard's profile): ISO 8608 "
                  f"class {ISO_ROUGH_CLASS} at its upper limit, G(0.1/m) = {ISO_ROUGH_GD_N0 * 1e6:.0f}e-6 m^3, "
                  "w = 2, 100 m, left/right coherence exp(-n/0.15)", 100.0,
                  _iso_builder(ISO_ROUGH_CLASS, ISO_ROUGH_GD_N0)),
        TrackSpec("washboard-sym", WASHBOARD_SPEED_KMH, "16 sinusoids 0.25-8 Hz at 10 km/h, A = 8 mm/f[Hz], "
                  "left = right", 120.0, _washboard_builder(False)),
        TrackSpec("washboard-asym", WASHBOARD_SPEED_KMH, "16 sinusoids 0.25-8 Hz at 10 km/h, A = 8 mm/f[Hz], "
                  "right shifted by pi", 120.0, _washboard_builder(True)),
    ]
    for name, nf in NF_TRACKS.items():
        kind = "antisymmetric" if nf.antisymmetric else "symmetric"
        specs.append(TrackSpec(name, nf.speed_kmh, f"{kind} sine, wavelength {nf.wavelength_m} m, amplitude "
                               f"{nf.amplitude_m * 1e3:.0f} mm: {nf.frequency_hz} Hz at {nf.speed_kmh / 3.6:.2f} m/s",
                               max(40.0, 30 * nf.wavelength_m), _nf_builder(nf)))
    specs.append(TrackSpec("bump-sym", 8.0, f"(1-cos) bump {BUMP_HEIGHT_M * 1e3:.0f} mm x {BUMP_LENGTH_M} m "
                           "on both tracks at 10 m", 30.0, _bump_builder(True)))
    specs.append(TrackSpec("bump-asym", 8.0, f"(1-cos) bump {BUMP_HEIGHT_M * 1e3:.0f} mm x {BUMP_LENGTH_M} m "
                           "on the left track at 10 m", 30.0, _bump_builder(False)))
    for cls in "ABCDEFGH":
        specs.append(TrackSpec(f"iso8608-{cls}", 10.0, f"ISO 8608 class {cls} random road, "
                               f"G(0.1/m) = {ISO8608_GD_N0[cls] * 1e6:.0f}e-6 m^3, 100 m", 100.0, _iso_builder(cls),
                               stream="iso8608"))
    return {s.name: s for s in specs}


TRACKS: dict[str, TrackSpec] = _specs()


@functools.lru_cache(maxsize=1)
def default_contact_length_m() -> float:
    """``suspension.tire_contact_length_m`` of the nominal vehicle (plant_sim/data/nominal.toml)."""
    from plant_sim.params import load_vehicle  # noqa: PLC0415
    return float(load_vehicle().suspension.tire_contact_length_m)


def make_track(name: str, seed: int = 0, speed_kmh: float | None = None,
               contact_length_m: float | None = None) -> Track:
    """The named track, reproducible from ``seed``; ``speed_kmh`` defaults to the track's own.
    The profile is enveloped by the tire contact length (default: the nominal vehicle's
    ``suspension.tire_contact_length_m``; 0 gives the road itself)."""
    try:
        spec = TRACKS[name]
    except KeyError:
        raise ValueError(f"unknown track {name!r} (known: {', '.join(TRACKS)})") from None
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), _stable_hash(spec.stream or name)]))
    left, right, dx = spec.builder(spec, rng)
    speed = spec.default_speed_kmh if speed_kmh is None else float(speed_kmh)
    contact = default_contact_length_m() if contact_length_m is None else float(contact_length_m)
    return Track(name, 0.0, dx, left, right, spec.length_m, speed, spec.description, contact)


def make_step_track(height_m: float, at_m: float = 5.0, length_m: float = 20.0, ramp_m: float = 0.05,
                    right: bool = True) -> Track:
    """A road step (a smoothed ramp over ``ramp_m``) for tests and drop/impact studies; a negative
    height is a drop. On both tracks unless ``right`` is False."""
    x = _grid(length_m)
    u = np.clip((x - at_m) / ramp_m, 0.0, 1.0)
    z = height_m * (u * u * (3 - 2 * u))
    return Track(f"step{height_m * 1e3:+.0f}mm", 0.0, _GRID_DX_M, z, z.copy() if right else np.zeros_like(z),
                 length_m, 10.0, f"step of {height_m * 1e3:.0f} mm at {at_m} m")


def _stable_hash(name: str) -> int:
    # Python's hash() is salted per process; the seed must not depend on it.
    return int.from_bytes(hashlib.sha256(name.encode("utf-8")).digest()[:8], "little")
