"""The real KITTI-360 sensor rig as constants, and writers/readers of its calibration files.

Numbers are copied from the KITTI-360 calibration (the sample in ../shared/data/kitti360-sample:
calib_cam_to_pose.txt, calib_cam_to_velo.txt, perspective.txt, image_02.yaml, image_03.yaml), so
synthetic data shares the real geometry: cameras ~1.6 m (image_00) and ~0.7 m (fisheyes) ahead of
the IMU, fisheyes looking left (image_02) and right (image_03), the Velodyne above the IMU.

Conventions: T_a<-b is a 4x4 matrix with p_a = T_a<-b . p_b.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from orchestrator.data.camera import MeiCamera
from orchestrator.util import atomic_write


def _rigid(rows: list[float]) -> np.ndarray:
    t = np.eye(4)
    t[:3, :] = np.asarray(rows, dtype=np.float64).reshape(3, 4)
    return t


# calib_cam_to_pose.txt: T_imu<-cam_k (unrectified camera frames).
CAM_TO_POSE: dict[str, np.ndarray] = {
    "image_00": _rigid([0.0371783278, -0.0986182135, 0.9944306009, 1.5752681039,
                        0.9992675562, -0.0053553387, -0.0378902567, 0.0043914093,
                        0.0090621821, 0.9951109327, 0.0983468786, -0.6500000000]),
    "image_01": _rigid([0.0194000864, -0.1051529641, 0.9942668106, 1.5977241400,
                        0.9997374956, -0.0100836652, -0.0205732716, 0.5981494900,
                        0.0121891942, 0.9944049345, 0.1049297370, -0.6488433108]),
    "image_02": _rigid([0.9995185086, 0.0041276589, -0.0307524527, 0.7264036936,
                        -0.0307926666, 0.0100608424, -0.9994751579, -0.1499658517,
                        -0.0038160970, 0.9999408692, 0.0101830998, -1.0686400091]),
    "image_03": _rigid([-0.9996821702, 0.0005703407, -0.0252038325, 0.7016842127,
                        -0.0252033830, 0.0007820814, 0.9996820384, 0.7463650950,
                        0.0005898709, 0.9999995315, -0.0007674583, -1.0751978255]),
}

# calib_cam_to_velo.txt: T_velo<-cam0.
CAM0_TO_VELO: np.ndarray = _rigid([0.04307104361, -0.08829286498, 0.995162929, 0.8043914418,
                                   -0.999004371, 0.007784614041, 0.04392796942, 0.2993489574,
                                   -0.01162548558, -0.9960641394, -0.08786966659, -0.1770225824])

# The Velodyne in the IMU frame: T_imu<-velo = T_imu<-cam0 . inv(T_velo<-cam0).
VELO_TO_POSE: np.ndarray = CAM_TO_POSE["image_00"] @ np.linalg.inv(CAM0_TO_VELO)

# perspective.txt (rectified perspective cameras; only image_00 is needed for the perspective mode).
# The raw-camera K/D/R/T lines are kept so the written file has the real layout.
PERSPECTIVE_LINES: tuple[str, ...] = (
    "calib_time: 17-Feb-2016 14:23:48",
    "corner_dist: 0.100000",
    "S_00: 1392.000000 512.000000",
    "K_00: 788.629315 0.000000 687.158398 0.000000 786.382230 317.752196 0.000000 0.000000 0.000000",
    "D_00: -0.344441 0.141678 0.000414 -0.000222 -0.029608",
    "R_00: 1.000000 0.000000 0.000000 0.000000 1.000000 0.000000 0.000000 0.000000 1.000000",
    "T_00: 0.000000 0.000000 0.000000",
    "S_rect_00: 1408.000000 376.000000",
    "R_rect_00: 0.999974 -0.007141 -0.000089 0.007141 0.999969 -0.003247 0.000112 0.003247 0.999995",
    "P_rect_00: 552.554261 0.000000 682.049453 0.000000 0.000000 552.554261 238.769549 0.000000 "
    "0.000000 0.000000 1.000000 0.000000",
    "S_01: 1392.000000 512.000000",
    "K_01: 785.134093 0.000000 686.437073 0.000000 782.346289 321.352788 0.000000 0.000000 0.000000",
    "D_01: -0.353195 0.161996 0.000383 -0.000242 -0.041476",
    "R_01: 0.999837 0.004862 -0.017390 -0.004974 0.999967 -0.006389 0.017358 0.006474 0.999828",
    "T_01: -0.594052 0.007198 -0.010233",
    "S_rect_01: 1408.000000 376.000000",
    "R_rect_01: 0.999778 -0.012115 0.017222 0.012059 0.999922 0.003351 -0.017261 -0.003143 0.999846",
    "P_rect_01: 552.554261 0.000000 682.049453 -328.318735 0.000000 552.554261 238.769549 0.000000 "
    "0.000000 0.000000 1.000000 0.000000",
)
P_RECT_00: np.ndarray = np.array([[552.554261, 0.0, 682.049453, 0.0],
                                  [0.0, 552.554261, 238.769549, 0.0],
                                  [0.0, 0.0, 1.0, 0.0]])
R_RECT_00: np.ndarray = np.array([[0.999974, -0.007141, -0.000089],
                                  [0.007141, 0.999969, -0.003247],
                                  [0.000112, 0.003247, 0.999995]])
S_RECT_00: tuple[int, int] = (1408, 376)  # (width, height)

# image_02.yaml / image_03.yaml (MEI model, 1400 x 1400).
FISHEYES: dict[str, MeiCamera] = {
    "image_02": MeiCamera(width=1400, height=1400, xi=2.2134047507854890e00,
                          k1=1.6798235660113681e-02, k2=1.6548773243373522e00,
                          p1=4.2223943394772046e-04, p2=4.2462134260997584e-04,
                          gamma1=1.3363220825849971e03, gamma2=1.3357883350012958e03,
                          u0=7.1694323510126321e02, v0=7.0576498308221585e02),
    "image_03": MeiCamera(width=1400, height=1400, xi=2.5535139132482758e00,
                          k1=4.9370396274089505e-02, k2=4.5068455478645308e00,
                          p1=1.3477698472982495e-03, p2=-7.0340482615055284e-04,
                          gamma1=1.4854388981875156e03, gamma2=1.4849477411748708e03,
                          u0=6.9888316784030962e02, v0=6.9814541887723055e02),
}

# KITTI-360's sick laser calibration; not used here, written so the folder matches the real one.
SICK_TO_VELO_LINE = ("0.9998328856 -0.01305514558 -0.01279702916 -0.3971222434 0.01322436405 0.9998250388 "
                     "0.01322905751 -0.009085164561 0.0126220829 -0.01339607931 0.9998305997 -0.07072622777")


def _fmt(values: np.ndarray) -> str:
    return " ".join(f"{v:.10f}" for v in np.asarray(values, dtype=np.float64).ravel())


def cam_to_pose_text(*, cams: dict[str, np.ndarray] | None = None) -> str:
    """calib_cam_to_pose.txt: `image_0X: ` + 12 numbers (3x4 row-major) per line, trailing space as in the original."""
    cams = CAM_TO_POSE if cams is None else cams
    return "".join(f"{name}: {_fmt(t[:3, :])} \n" for name, t in cams.items())


def cam_to_velo_text(*, transform: np.ndarray | None = None) -> str:
    """calib_cam_to_velo.txt: one line of 12 numbers (3x4 row-major T_velo<-cam0)."""
    t = CAM0_TO_VELO if transform is None else transform
    return _fmt(t[:3, :]) + "\n"


def mei_yaml_text(*, name: str, cam: MeiCamera) -> str:
    """image_0X.yaml in the OpenCV FileStorage layout KITTI-360 ships (`%YAML:1.0` first line)."""
    return (
        "%YAML:1.0\n"
        "model_type: MEI\n"
        f"camera_name: {name}\n"
        f"image_width: {cam.width}\n"
        f"image_height: {cam.height}\n"
        "mirror_parameters:\n"
        f"   xi: {cam.xi:.16e}\n"
        "distortion_parameters:\n"
        f"   k1: {cam.k1:.16e}\n"
        f"   k2: {cam.k2:.16e}\n"
        f"   p1: {cam.p1:.16e}\n"
        f"   p2: {cam.p2:.16e}\n"
        "projection_parameters:\n"
        f"   gamma1: {cam.gamma1:.16e}\n"
        f"   gamma2: {cam.gamma2:.16e}\n"
        f"   u0: {cam.u0:.16e}\n"
        f"   v0: {cam.v0:.16e}\n"
    )


def write_calibration(*, folder: Path, fisheyes: dict[str, MeiCamera] | None = None) -> list[Path]:
    """Write KITTI-360's calibration/ folder (real numbers; `fisheyes` overrides the yaml intrinsics,
    e.g. a downscaled render). Returns the written paths."""
    fisheyes = FISHEYES if fisheyes is None else fisheyes
    files = {
        "calib_cam_to_pose.txt": cam_to_pose_text(),
        "calib_cam_to_velo.txt": cam_to_velo_text(),
        "calib_sick_to_velo.txt": SICK_TO_VELO_LINE + "\n",
        "perspective.txt": "\n".join(PERSPECTIVE_LINES) + "\n",
        **{f"{name}.yaml": mei_yaml_text(name=name, cam=cam) for name, cam in fisheyes.items()},
    }
    out = []
    for name, text in files.items():
        atomic_write(folder / name, text)
        out.append(folder / name)
    return out


# KITTI-360's IMU frame is x forward, y right, z down; the "vehicle" frame of panoramas is
# x forward, y left, z up (a rotation by pi about x, its own inverse): p_vehicle = IMU_TO_VEHICLE . p_imu.
IMU_TO_VEHICLE: np.ndarray = np.diag([1.0, -1.0, -1.0, 1.0])

# Where the directly rendered panorama is taken from, in the IMU frame: the midpoint of the two
# fisheye centres, which minimises the parallax against a panorama stitched from them. Axes: vehicle.
PANO_CENTER_IMU: np.ndarray = 0.5 * (CAM_TO_POSE["image_02"][:3, 3] + CAM_TO_POSE["image_03"][:3, 3])
# T_imu<-pano: rotation vehicle -> IMU, translation = PANO_CENTER_IMU.
PANO_TO_POSE: np.ndarray = np.linalg.inv(IMU_TO_VEHICLE).copy()
PANO_TO_POSE[:3, 3] = PANO_CENTER_IMU
