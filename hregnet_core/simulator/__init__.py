"""A LiDAR simulator that writes KITTI-format drives (see ``hregnet simulate``).

    simulate_drive(out_root, sequence="00", frames=100, seed=0, trajectory=None, scene="urban")
    Simulator(seed=0, scene="urban", frames=100).drive()  # -> (points [N, 4], pose_lidar [4, 4])

Scenes: ``urban`` (a seeded town), ``tunnel`` and ``flat`` (degenerate cases). ``DrivingStyle``,
``TownStyle`` and ``Traffic`` (moving cars and pedestrians) vary a drive; every default is the
shipped drive. ``randomised_drive(seed)`` draws all of them, and the sensor, for one drive.
"""
from hregnet_core.simulator.drive import Simulator, kitti_typical_calibration, simulate_drive
from hregnet_core.simulator.randomisation import DriveRandomisation, randomised_drive
from hregnet_core.simulator.scanner import ScannerConfig
from hregnet_core.simulator.scenes import SCENES, TownStyle
from hregnet_core.simulator.traffic import Traffic
from hregnet_core.simulator.trajectory import DrivingStyle

__all__ = ["SCENES", "DriveRandomisation", "DrivingStyle", "ScannerConfig", "Simulator",
           "TownStyle", "Traffic", "kitti_typical_calibration", "randomised_drive",
           "simulate_drive"]
