"""Per-drive randomisation: the driving, the town, the sensor and the traffic, from one seed.

    r = randomised_drive(seed)            # a DriveRandomisation, the same for the same seed
    simulate_drive(root, "tr000", frames=70, seed=seed, **r.simulate_kwargs())

Every value lies in the range named after it in ``RANGES`` (``beams`` among ``BEAMS``);
highway drives (a ``HIGHWAY_SHARE`` of them) draw from the faster, wider, emptier parts of
those ranges. The drive's world and noise come from the drive's own seed, as before; the
randomisation draws from a stream of its own.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from hregnet_core.simulator.scanner import ScannerConfig, even_elevations_deg
from hregnet_core.simulator.scenes import TownStyle
from hregnet_core.simulator.traffic import Traffic
from hregnet_core.simulator.trajectory import DrivingStyle

HIGHWAY_SHARE = 0.2
MOTION_DISTORTION_SHARE = 0.5
SHAKE_SHARE = 0.25  # drives with a yaw oscillation (a jerky mount)
BEAMS = (32, 64, 128)  # 64: the HDL-64E's own layout; 32 and 128: evenly spaced beams
BEAM_SHARES = (0.25, 0.5, 0.25)
AZIMUTH_STEPS = {32: 2170, 64: 2083, 128: 1800}  # HDL-32E, HDL-64E, VLS-128 at 10 Hz
HDL64_FOV_DEG = (2.0, -24.9)
# The urban and highway parts of RANGES (car_speed_mps: the moving cars' speeds).
URBAN = {"max_speed_mps": (8.0, 20.0), "town_density": (0.1, 1.0),
         "road_half_width_m": (4.0, 6.0), "car_speed_mps": (3.0, 14.0)}
HIGHWAY = {"max_speed_mps": (18.0, 25.0), "town_density": (0.0, 0.3),
           "road_half_width_m": (6.5, 9.0), "car_speed_mps": (15.0, 25.0)}
FOV_DEG = {32: ((5.0, 15.0), (-31.0, -16.0)), 128: ((2.0, 15.0), (-25.0, -16.0))}
RANGES = {
    "max_speed_mps": (8.0, 25.0),
    "lateral_accel_mps2": (1.5, 4.0),  # the turn rate at speed
    "town_density": (0.0, 1.0),
    "open_stretch": (0.0, 0.5),
    "road_half_width_m": (4.0, 9.0),
    "mount_height_m": (1.5, 2.1),
    "tilt_roll_deg": (-2.0, 2.0),
    "tilt_pitch_deg": (-3.0, 3.0),
    "range_noise_m": (0.01, 0.04),
    "dropout": (0.0, 0.08),
    "upper_fov_deg": (2.0, 15.0),
    "lower_fov_deg": (-31.0, -16.0),
    "cars": (0, 12),
    "pedestrians": (0, 10),  # none on a highway
    "shake_deg": (0.0, 4.0),  # 0: no shake; else at least 0.5
    "shake_hz": (0.5, 3.0),
}
SHAKE_DEG, SHAKE_HZ = (0.5, 4.0), (0.5, 3.0)


@dataclass(frozen=True)
class DriveRandomisation:
    """What one randomised drive varies (see ``RANGES``); ``simulate_kwargs()`` applies it."""

    seed: int
    highway: bool
    max_speed_mps: float
    lateral_accel_mps2: float
    town_density: float
    open_stretch: float
    road_half_width_m: float
    mount_height_m: float
    tilt_roll_deg: float
    tilt_pitch_deg: float
    range_noise_m: float
    dropout: float
    beams: int
    upper_fov_deg: float
    lower_fov_deg: float
    motion_distortion: bool
    cars: int
    pedestrians: int
    shake_deg: float
    shake_hz: float

    def simulate_kwargs(self) -> dict:
        """Keyword arguments of ``simulate_drive`` / ``Simulator`` for this drive."""
        elevations = None if self.beams == 64 else even_elevations_deg(
            self.beams, self.upper_fov_deg, self.lower_fov_deg)
        scanner = ScannerConfig(azimuth_steps=AZIMUTH_STEPS[self.beams],
                                mount_height_m=self.mount_height_m,
                                range_noise_m=self.range_noise_m, dropout=self.dropout,
                                motion_distortion=self.motion_distortion,
                                elevations_deg=elevations,
                                mount_tilt_deg=(self.tilt_roll_deg, self.tilt_pitch_deg))
        width = (self.road_half_width_m, self.road_half_width_m)
        kind = HIGHWAY if self.highway else URBAN
        return {"scanner": scanner,
                "driving": DrivingStyle(self.max_speed_mps, self.lateral_accel_mps2, self.highway),
                "town": TownStyle(self.town_density, self.open_stretch, width),
                "traffic": Traffic(self.cars, self.pedestrians, kind["car_speed_mps"]),
                "shake": (self.shake_deg, self.shake_hz) if self.shake_deg else None}

    def as_dict(self) -> dict:
        """The randomisation as plain values (as recorded in a drive's ``drive.json``)."""
        return asdict(self)


def randomised_drive(seed: int) -> DriveRandomisation:
    """The randomisation of drive ``seed``: the same seed always gives the same drive."""
    rng = np.random.default_rng([seed, 101])
    highway = bool(rng.random() < HIGHWAY_SHARE)
    kind = HIGHWAY if highway else URBAN

    def draw(name: str, ranges: dict = RANGES) -> float:
        return float(rng.uniform(*ranges[name]))

    beams = int(rng.choice(BEAMS, p=BEAM_SHARES))
    upper, lower = HDL64_FOV_DEG if beams == 64 else (rng.uniform(*r) for r in FOV_DEG[beams])
    shaken = rng.random() < SHAKE_SHARE
    return DriveRandomisation(
        seed=seed, highway=highway, max_speed_mps=draw("max_speed_mps", kind),
        lateral_accel_mps2=draw("lateral_accel_mps2"), town_density=draw("town_density", kind),
        open_stretch=draw("open_stretch"), road_half_width_m=draw("road_half_width_m", kind),
        mount_height_m=draw("mount_height_m"), tilt_roll_deg=draw("tilt_roll_deg"),
        tilt_pitch_deg=draw("tilt_pitch_deg"), range_noise_m=draw("range_noise_m"),
        dropout=draw("dropout"), beams=beams, upper_fov_deg=float(upper),
        lower_fov_deg=float(lower),
        motion_distortion=bool(rng.random() < MOTION_DISTORTION_SHARE),
        cars=int(rng.integers(RANGES["cars"][0], RANGES["cars"][1] + 1)),
        pedestrians=0 if highway else int(rng.integers(0, RANGES["pedestrians"][1] + 1)),
        shake_deg=float(rng.uniform(*SHAKE_DEG)) if shaken else 0.0,
        shake_hz=float(rng.uniform(*SHAKE_HZ)))
