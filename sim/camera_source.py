"""The MuJoCo eye-in-hand camera as a :class:`CameraSource`.

Renders colour and depth of the scene (:mod:`sim.scene`, :class:`sim.render.RgbdRenderer`)
with the arm at the joint angles it is given, from one of:

- a robot driver (:class:`drivers.robot.RobotInterface`): each frame shows the arm at
  the driver's latest state (the sim-in-the-loop camera, live, endless);
- a callable returning joint positions [rad] (e.g. a running :class:`sim.scene.Simulation`);
- a recorded joint trajectory: times [s] and joint positions [rad], one frame per
  sample, then :class:`EndOfStream` (MuJoCo replay).

Only kinematics is evaluated (no physics step): the picture is exactly the given pose.
``MUJOCO_GL=egl`` renders headless on the CPU.

With ``gripper`` (a callable telling whether the gripper is commanded closed) the source
follows the task's object as well, kinematically: the fingers are drawn open or closed;
an object whose centre lies between the fingers when they close is carried with the
flange from then on; when they open it is set down upright where it is, resting on the
table or the place pad. This is what a camera that only knows the robot's reported
joints and gripper command can show of a physical simulation running elsewhere (the
mock robot's MuJoCo): it matches it as long as the grasp holds the object firmly.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from drivers.camera.source import CameraSource, EndOfStream
from vscbf_service.errors import CameraError
from vscbf_service.frame import Frame

JointProvider = Callable[[], Sequence[float]]


class MujocoSource(CameraSource):
    """Frames rendered by MuJoCo from ``scene`` (a SceneSpec or a bundled scene name).

    Give exactly one of ``robot`` (has ``state()`` with ``q_rad`` and ``timestamp_s``),
    ``joints`` (a callable returning 6 joint positions [rad]) or ``trajectory``
    (``(times_s, q_rad)`` with shapes (N,) and (N, 6)). ``width``/``height`` [px] default to
    the scene camera's.
    """

    name = "sim"

    def __init__(
        self,
        scene: Any = "paper",
        *,
        robot: Any = None,
        joints: JointProvider | None = None,
        trajectory: tuple[Sequence[float], Sequence[Sequence[float]]] | None = None,
        width: int | None = None,
        height: int | None = None,
        gripper: Callable[[], bool] | None = None,
    ):
        super().__init__()
        self._gripper_fn = gripper
        self._carried: np.ndarray | None = None  # object pose in the flange frame (4x4)
        self._object_pose: np.ndarray | None = None  # object pose in the base frame (4x4)
        self._closed = False
        given = sum(x is not None for x in (robot, joints, trajectory))
        if given != 1:
            raise CameraError(f"sim camera: give exactly one of robot, joints, trajectory (got {given})")
        self._scene_arg = scene
        self._robot = robot
        self._joints_fn = joints
        self._times: np.ndarray | None = None
        self._traj: np.ndarray | None = None
        if trajectory is not None:
            times = np.asarray(trajectory[0], dtype=float).reshape(-1)
            q = np.asarray(trajectory[1], dtype=float)
            if q.ndim != 2 or q.shape != (times.size, 6) or not np.all(np.isfinite(q)) or times.size == 0:
                raise CameraError(
                    f"sim camera: trajectory needs N times and (N, 6) finite joint positions, "
                    f"got {times.shape} and {q.shape}"
                )
            self._times, self._traj = times, q
        self._size = (width, height)
        self._index = 0
        self._t0 = 0.0
        self._sim: Any = None
        self._renderer: Any = None
        self._make_renderer: Callable[[], Any] = lambda: None

    @classmethod
    def from_recording(cls, path: str | Path, scene: Any = "paper", **kwargs: Any) -> MujocoSource:
        """MuJoCo replay of the joint states that :mod:`.recorder` wrote into a recording.

        Times are the recording's [s since its start]; raises :class:`CameraError` when
        the file holds no joint states.
        """
        from drivers.camera.recorder import JOINT_STATES_TOPIC
        from drivers.camera.rsbag import open_recording

        rec = open_recording(path)
        try:
            states = rec.joint_states(JOINT_STATES_TOPIC)
        finally:
            rec.close()
        if not states:
            raise CameraError(f"{path}: no joint states on {JOINT_STATES_TOPIC} to replay")
        times = [t * 1e-9 for t, _q in states]
        return cls(scene, trajectory=(times, [q for _t, q in states]), **kwargs)

    @property
    def frame_count(self) -> int | None:
        """Frames of a trajectory replay (None for an endless source)."""
        return None if self._times is None else int(self._times.size)

    def _open(self) -> None:
        from sim.render import RgbdRenderer
        from sim.scene import CAMERA_NAME, Simulation, build_model, load_scene

        scene = load_scene(self._scene_arg) if isinstance(self._scene_arg, str) else self._scene_arg
        model = build_model(scene)
        self._sim = Simulation(scene, model)
        w = self._size[0] or scene.camera.width_px
        h = self._size[1] or scene.camera.height_px
        # the GL context belongs to the thread that makes it: made by the first read
        self._make_renderer = lambda: RgbdRenderer(model, CAMERA_NAME, w, h, scene.camera.depth_range_m)

    def _start(self) -> None:
        self._index = 0
        self._t0 = time.monotonic()

    def _pose(self) -> tuple[np.ndarray, float]:
        if self._traj is not None and self._times is not None:
            if self._index >= self._times.size:
                raise EndOfStream(f"sim camera: trajectory of {self._times.size} samples replayed")
            q, t = self._traj[self._index], float(self._times[self._index])
        elif self._robot is not None:
            state = self._robot.state()
            q, t = np.asarray(state.q_rad, dtype=float), float(state.timestamp_s)
        else:
            assert self._joints_fn is not None
            q, t = np.asarray(self._joints_fn(), dtype=float), time.monotonic() - self._t0
        if q.shape != (6,) or not np.all(np.isfinite(q)):
            raise CameraError(f"sim camera: need 6 finite joint positions [rad], got {q}")
        return q, t

    def _read(self, timeout_s: float) -> Frame:
        q, t = self._pose()
        self._index += 1
        self._sim.reset(q)
        if self._gripper_fn is not None:
            self._follow_object(bool(self._gripper_fn()))
        self._sim.data.time = t
        if self._renderer is None:
            self._renderer = self._make_renderer()
        frame = self._renderer.render(self._sim.data)
        self._joints = tuple(float(x) for x in q)
        return frame

    def warm_up(self) -> None:
        """Make the renderer in the calling thread and render the scene's start pose once."""
        if self._sim is None:
            return
        if self._renderer is None:
            self._renderer = self._make_renderer()
        self._sim.reset()
        self._renderer.render(self._sim.data)

    def _follow_object(self, closed: bool) -> None:
        """Fingers, and the carried object, at the commanded gripper state (see the module docstring)."""
        import mujoco

        from sim.scene import GRIPPER_MAX_OPENING_M

        sim = self._sim
        model, data = sim.model, sim.data
        scene = sim.scene
        joint = model.body("object").jntadr[0]
        adr = int(model.jnt_qposadr[joint])
        if self._object_pose is None:
            R0, p0 = sim.body_pose("object")
            self._object_pose = _pose(R0, p0)
        R_f, p_f = sim.flange_pose()
        flange = _pose(R_f, p_f)
        if closed and not self._closed:  # closing: grasp if the object is between the fingers
            local = np.linalg.inv(flange) @ self._object_pose
            x, y, z = local[:3, 3]
            if abs(x) < 0.03 and abs(y) < 0.03 and 0.04 < z < 0.16:
                self._carried = local
        elif not closed and self._closed and self._carried is not None:  # opening: set it down
            pose = flange @ self._carried
            self._carried = None
            yaw = float(np.arctan2(pose[1, 0], pose[0, 0]))
            c, s_ = np.cos(yaw), np.sin(yaw)
            R = np.array([[c, -s_, 0.0], [s_, c, 0.0], [0.0, 0.0, 1.0]])
            _, pad = sim.body_pose("place")
            side = scene.place.marker.plate_m * 1.6
            on_pad = bool(np.all(np.abs(pose[:2, 3] - pad[:2]) < side / 2))
            bottom = scene.table.top_z_m + (0.002 if on_pad else 0.0)
            centre = np.array([pose[0, 3], pose[1, 3], bottom + scene.object.size_m[2] / 2])
            self._object_pose = _pose(R, centre)
        self._closed = closed
        if self._carried is not None:
            self._object_pose = flange @ self._carried
        pose = self._object_pose
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, np.ascontiguousarray(pose[:3, :3]).reshape(-1))
        data.qpos[adr:adr + 3] = pose[:3, 3]
        data.qpos[adr + 3:adr + 7] = quat
        opening = scene.object.size_m[0] if closed else scene.robot.gripper_opening_m
        opening = min(opening, GRIPPER_MAX_OPENING_M)
        data.qpos[sim._finger_q] = (GRIPPER_MAX_OPENING_M - opening) / 2
        mujoco.mj_forward(model, data)

    def _close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        self._sim = None


def _pose(R: np.ndarray, p: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = p
    return T
