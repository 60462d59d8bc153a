"""RealSense recordings of `cell calibrate cameras`, for the command's hardware path.

`record_calibration` runs the calibration procedure itself (`cell.app.calibration.procedure`,
then the container registration's frame at home, as `cell.app.calibration.run` does) for one
camera on a render rig built from a sim device file: the sim world with the ChArUco board on
the tool and the camera at its true pose (off the configured one by `sim.calibration_error`,
seen through the camera profile's sensor model), an arm that puts the carriage exactly at every
pose it is sent and reports that pose back (as the fake UR controller does), and a clock that
only counts. Each frame the procedure captures becomes one frame of a `.db3`, in capture order,
after `warmup_frames` lead-in frames that the driver drops by number and before two tail frames
that the recorder may lose.

Played back by `drivers.realsense` (one frame per capture, in order) while `drivers.ur` drives
the fake controller, the procedure detects the same corners, so it plans and commands the same
poses, and each capture gets the frame rendered at the pose the arm reports.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cell.app.calibration.containers import register_containers
from cell.app.calibration.procedure import CalibrationRefused, CameraRun, calibrate_camera, move_and_settle
from cell.app.calibration.run import pose_list
from cell.base.config import LoadedConfig
from cell.base.devices import DeviceLifecycle
from cell.base.errors import SafetyLimitError
from cell.base.geometry import rotvec_to_matrix
from cell.base.hal import ArmMode, ArmStatus, Camera, CameraStatus, Intrinsics, Pose, RGBDFrame
from cell.runtime.config_loading import load_config
from cell.runtime.factory import build_cell
from cell.runtime.safety import SafeArm
from sim_backend.world import SimWorld
from tests.drivers.synthetic_realsense import record_sequence, scene_of_frame

log = logging.getLogger(__name__)

# rs.option.depth_units of the d415 camera profile (config/sim.yaml): 0.1 mm.
DEPTH_UNITS_M = 0.0001
# The recorder may not write the last framesets it is given.
TAIL_FRAMES = 2
# The TCP frame (z along the fingers) in the carriage body's frame (z up), as in sim_backend.
_BODY_T_TOOL_ROT = np.diag([1.0, -1.0, -1.0])


@dataclass(frozen=True)
class CalibrationRecording:
    """A recorded calibration of `camera` and what the rig knew while rendering it.

    Attributes:
        path: the `.db3` file.
        camera: the camera calibrated.
        serial: the serial the recording reports.
        warmup_frames: lead-in frames before the first capture (the driver's `warmup_frames`).
        captures: frames the procedure captured (the recording holds these after the lead-in).
        commanded: every pose the procedure sent the arm, in order (the views, then home).
        t_base_cam_true: the camera's true pose in the rig's world (what a calibration should find).
        run: the rig's own calibration of the camera, or None when it was refused.
        refusal: the rig's refusal, or "".
    """

    path: Path
    camera: str
    serial: str
    warmup_frames: int
    captures: int
    commanded: list[Pose]
    t_base_cam_true: np.ndarray
    run: CameraRun | None
    refusal: str


class PosedArm(DeviceLifecycle):
    """An arm over the sim world that is where it is sent at once: each moveL puts the carriage
    (and the board on it) exactly at the pose, with no physics step, and `tcp_pose` reports that
    pose as sent. (It imports mujoco where it uses it: `sim_backend` must load first, to pick
    mujoco's GL backend.)"""

    def __init__(self, world: SimWorld) -> None:
        import mujoco

        m = world.model
        self.world = world
        joint = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "carriage_free")
        self._qpos = int(m.jnt_qposadr[joint])
        self._dof = int(m.jnt_dofadr[joint])
        self._mocap = int(m.body_mocapid[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "tcp_target")])
        self._pose = world.tcp_pose()
        self.commanded: list[Pose] = []
        self._connected = False

    @property
    def is_connected(self) -> bool:
        return self._connected

    def connect(self) -> None:
        self._connected = True

    def close(self) -> None:
        self._connected = False

    def move_linear(self, pose: Pose, speed_mps: float, accel_mps2: float) -> None:
        import mujoco

        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, (rotvec_to_matrix(pose.rotvec) @ _BODY_T_TOOL_ROT).reshape(9))
        d = self.world.data
        d.qpos[self._qpos : self._qpos + 3] = pose.position_m
        d.qpos[self._qpos + 3 : self._qpos + 7] = quat
        d.qvel[self._dof : self._dof + 6] = 0.0
        d.mocap_pos[self._mocap] = pose.position_m
        d.mocap_quat[self._mocap] = quat
        mujoco.mj_forward(self.world.model, d)
        self._pose = pose
        self.commanded.append(pose)

    def move_joint(self, q_rad: Sequence[float], speed_radps: float, accel_radps2: float) -> None:
        raise SafetyLimitError("the render rig's arm only takes moveL (the calibration's moves)")

    def stop(self, decel_mps2: float = 2.0) -> None:
        """Nothing moves between commands."""

    def is_moving(self) -> bool:
        return False

    def tcp_pose(self) -> Pose:
        return self._pose

    def joint_positions(self) -> list[float]:
        return self._pose.as_list()

    def status(self) -> ArmStatus:
        return ArmStatus(ArmMode.IDLE, connected=self._connected, active=self._connected)


class CapturingCamera(DeviceLifecycle):
    """A camera that keeps every frame it captures, in order."""

    def __init__(self, camera: Camera) -> None:
        self.camera = camera
        self.frames: list[RGBDFrame] = []

    @property
    def is_connected(self) -> bool:
        return self.camera.is_connected

    def connect(self) -> None:
        self.camera.connect()

    def close(self) -> None:
        self.camera.close()

    def capture(self) -> RGBDFrame:
        frame = self.camera.capture()
        self.frames.append(frame)
        return frame

    def intrinsics(self) -> Intrinsics:
        return self.camera.intrinsics()

    def status(self) -> CameraStatus:
        return self.camera.status()


class CountingClock:
    """Time passes only in `advance`, and nothing is stepped: the rig's world stays where the arm
    put it."""

    simulated = True

    def __init__(self) -> None:
        self._now_s = 0.0

    def now_s(self) -> float:
        return self._now_s

    def advance(self, dt_s: float) -> None:
        self._now_s += dt_s


def record_calibration(
    loaded: LoadedConfig,
    camera: str,
    path: Path,
    *,
    views: int,
    warmup_frames: int,
    serial: str,
    board: bool = True,
) -> CalibrationRecording:
    """Record `camera`'s calibration with `views` planned views on the rig of the sim device
    file `loaded` (empty bin) to `path`; `board=False` leaves the board off the tool, so the
    procedure refuses after its views and the recording holds those."""
    cfg = loaded.config
    cal = cfg.calibration
    assert cal is not None, "the device file needs a calibration: section"
    sim_cell = build_cell(loaded, bin_count=0, calibration_board=board)
    assert sim_cell.sim is not None, "the render rig needs a sim device file"
    world = sim_cell.sim.world
    arm = PosedArm(world)
    cam = CapturingCamera(sim_cell.cameras[camera])
    rig = dataclasses.replace(
        sim_cell, arm=SafeArm(arm, cfg.safety), cameras={camera: cam}, clock=CountingClock()
    )
    run: CameraRun | None = None
    refusal = ""
    try:
        rig.connect()
        rig.activate()
        try:
            run = calibrate_camera(rig, camera, views)
        except CalibrationRefused as exc:
            refusal = str(exc)
        else:
            assert run.result is not None
            move_and_settle(rig, Pose.from_list(cfg.geometry.home_pose), cal.speed_mps)
            register_containers(rig, {camera: run.result.t_base_cam})
        t_true = world.camera_t_base_cam(camera)
    finally:
        rig.close()
    scenes = [scene_of_frame(f, serial=serial, depth_units_m=DEPTH_UNITS_M) for f in cam.frames]
    record_sequence([scenes[0]] * warmup_frames + scenes + [scenes[-1]] * TAIL_FRAMES, path)
    return CalibrationRecording(
        path, camera, serial, warmup_frames, len(scenes), list(arm.commanded), t_true, run, refusal
    )


def main() -> None:
    """Record a camera's calibration for a by-hand `cell calibrate cameras` on the fake controller
    (`playback_file:` in the device file, with the same `--views` and `warmup_frames`)."""
    import argparse

    parser = argparse.ArgumentParser(description=main.__doc__)
    parser.add_argument("path", type=Path, help="output .db3 file")
    parser.add_argument("--config", type=Path, default=Path("config/sim.yaml"), help="sim device file")
    parser.add_argument("--camera", default="bin_camera", choices=("bin_camera", "tray_camera"))
    parser.add_argument("--views", type=int, default=8, help="planned views (the command's --views)")
    parser.add_argument("--warmup-frames", type=int, default=2, help="the camera's warmup_frames")
    parser.add_argument("--serial", default="SW0001", help="the serial the recording reports")
    parser.add_argument("--no-board", action="store_true", help="leave the board off the tool")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    rec = record_calibration(
        load_config(args.config, calibration_missing_ok=True),
        args.camera,
        args.path,
        views=args.views,
        warmup_frames=args.warmup_frames,
        serial=args.serial,
        board=not args.no_board,
    )
    log.info(
        "%s: %d captures after %d lead-in frames; true camera pose %s; %s",
        rec.path,
        rec.captures,
        rec.warmup_frames,
        [round(v, 6) for v in pose_list(rec.t_base_cam_true)],
        rec.refusal or "the rig's calibration succeeded",
    )


if __name__ == "__main__":
    main()
