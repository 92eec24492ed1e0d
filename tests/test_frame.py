import numpy as np
import pytest

from vscbf_service.errors import CameraError
from vscbf_service.frame import DistortionModel, Frame, Intrinsics, depth_from_raw

K = Intrinsics(640, 480, 615.0, 615.0, 319.5, 239.5)


def make(color=None, depth=None, intr=K, **kw):
    color = np.zeros((480, 640, 3), np.uint8) if color is None else color
    depth = np.full((480, 640), 0.5, np.float32) if depth is None else depth
    args = dict(depth_scale_m=1.0, device_timestamp_s=0.0, host_timestamp_s=1.0, frame_number=0)
    args.update(kw)
    return Frame(color, depth, intr, intr, **args)


def test_valid_frame_is_read_only():
    f = make()
    assert (f.width, f.height) == (640, 480)
    with pytest.raises(ValueError):
        f.depth_m[0, 0] = 1.0
    assert f.valid_depth.all()


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        (dict(color=np.zeros((480, 640, 3), np.float32)), "uint8"),
        (dict(color=np.zeros((480, 640), np.uint8)), "uint8"),
        (dict(depth=np.full((480, 640), 0.5, np.float64)), "float32"),
        (dict(depth=np.zeros((480, 640), np.float32)), "NaN"),
        (dict(depth=np.full((240, 320), 0.5, np.float32)), "intrinsics"),
        (dict(depth_scale_m=0.0), "depth_scale_m"),
        (dict(frame_number=-1), "frame_number"),
        (dict(host_timestamp_s=float("nan")), "host_timestamp_s"),
    ],
)
def test_invalid_frames_are_refused(kwargs, message):
    with pytest.raises(CameraError, match=message):
        make(**kwargs)


def test_intrinsics_validation():
    with pytest.raises(CameraError, match="fx"):
        Intrinsics(640, 480, 0.0, 615.0, 320, 240)
    with pytest.raises(CameraError, match="coeffs"):
        Intrinsics(640, 480, 615.0, 615.0, 320, 240, coeffs=(0.0, 0.0))  # type: ignore[arg-type]
    with pytest.raises(CameraError, match="size"):
        Intrinsics(0, 480, 615.0, 615.0, 320, 240)


def test_project_deproject_round_trip():
    pts = np.array([[0.1, -0.05, 0.6], [0.0, 0.0, 1.0]])
    uv = K.project(pts)
    assert np.allclose(uv[1], [319.5, 239.5])
    assert np.allclose(K.deproject(uv, pts[:, 2]), pts)
    bc = Intrinsics(640, 480, 615.0, 615.0, 319.5, 239.5, DistortionModel.BROWN_CONRADY, (0.0,) * 5)
    assert np.allclose(bc.project(pts), uv)
    distorted = Intrinsics(
        640, 480, 615.0, 615.0, 319.5, 239.5, DistortionModel.BROWN_CONRADY, (0.1, 0, 0, 0, 0)
    )
    assert not np.allclose(distorted.project(pts[:1]), uv[:1])
    with pytest.raises(CameraError):
        Intrinsics(
            640, 480, 615.0, 615.0, 319.5, 239.5, DistortionModel.KANNALA_BRANDT4, (0.1, 0, 0, 0, 0)
        ).project(pts)


def test_depth_from_raw_marks_zero_invalid():
    raw = np.array([[0, 1000], [250, 0]], np.uint16)
    d = depth_from_raw(raw, 0.001)
    assert d.dtype == np.float32
    assert np.isnan(d[0, 0]) and np.isnan(d[1, 1])
    assert d[0, 1] == pytest.approx(1.0) and d[1, 0] == pytest.approx(0.25)
