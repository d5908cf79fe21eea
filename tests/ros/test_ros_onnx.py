"""The ROS 2 node on the onnxruntime backend, with real rclpy and real onnxruntime: a tiny
exported graph gives on ~/label the label map of Predictor.from_model of its runner, and bad
backend parameters stop the node at start. Skipped where the ros or onnx extra is missing."""
import numpy as np
import pytest

pytest.importorskip("rclpy")
pytest.importorskip("onnx")
pytest.importorskip("onnxruntime")

from msm_plugin.data.transforms import depth_to_xyz  # noqa: E402
from msm_plugin.export import OnnxRuntimeModel, export_onnx, load_first_stage  # noqa: E402
from msm_plugin.inference import Predictor  # noqa: E402
from msm_plugin.utils.errors import UserInputError  # noqa: E402
from helpers.ros_harness import DOMAIN_ID, RosGraph, make_frame  # noqa: E402
from helpers.tiny_model import save_tiny_model  # noqa: E402

H, W = 120, 160
SEC = 1_000_000_000


@pytest.fixture(scope="module")
def onnx_file(tmp_path_factory):
    """A tiny seeded model of the real-frames layout (input size 48 x 64, a table refiner),
    exported at its input size."""
    d = tmp_path_factory.mktemp("ros_onnx")
    cfg, weights = save_tiny_model(d)
    first_stage, test_time = load_first_stage(cfg, weights)
    export_onnx(first_stage, str(d / "tiny.onnx"), height=48, width=64, test_time=test_time)
    return str(d / "tiny.onnx")


def test_onnxruntime_backend_label_is_the_runners(onnx_file):
    bgr, depth_mm, camera = make_frame(0, height=H, width=W)
    runner = OnnxRuntimeModel(onnx_file=onnx_file, num_threads=1)
    assert runner.input_size == (48, 64) and runner.table_refiner_config is not None
    want = Predictor.from_model(runner, input_size=runner.input_size, table_refine=runner.build_table_refiner()
                                ).predict(bgr, depth_to_xyz(depth_mm.astype(np.float32) / 1000.0, camera))
    assert want.label_map.max() >= 1
    with RosGraph(None, namespace="/t_onnx", backend="onnxruntime", onnx=onnx_file, num_threads=1) as g:
        assert isinstance(g.node.predictor.model.model, OnnxRuntimeModel)
        g.publish_camera_info(camera, H, W)
        g.wait_until(lambda: g.node._camera_info is not None, what="camera_info")
        g.publish_pair(bgr, depth_mm, 5 * SEC)
        g.wait_until(lambda: g.label_at(5 * SEC) is not None, what="the label")
        np.testing.assert_array_equal(g.label_at(5 * SEC), want.label_map)


def test_onnxruntime_backend_runs_the_zoom_in_graph(onnx_file):
    from msm_plugin.export import build_onnxruntime_predictor
    from msm_plugin.modeling.zoom_in import ZoomInRefiner

    with RosGraph(None, namespace="/t_onnx_zoom", backend="onnxruntime", onnx=onnx_file, zoom_in_onnx=onnx_file,
                  num_threads=1) as g:
        zoom = g.node.predictor.model.model
        assert isinstance(zoom, ZoomInRefiner) and isinstance(zoom.second_stage, OnnxRuntimeModel)
        want = build_onnxruntime_predictor(onnx_file, zoom_in_onnx=onnx_file, num_threads=1).model.model
        assert (zoom.crop_size, zoom.keep_unrefined) == (want.crop_size, True)


@pytest.mark.parametrize("params, match", [
    ({"backend": "tensorrt"}, "parameter backend is 'tensorrt'; expected one of torch, onnxruntime"),
    ({"backend": "onnxruntime"}, "onnx is empty"),
    ({"onnx": "model.onnx"}, "parameter onnx needs backend:=onnxruntime"),
    ({"zoom_in_onnx": "zoom.onnx"}, "parameter zoom_in_onnx needs backend:=onnxruntime"),
    ({"backend": "onnxruntime", "onnx": "model.onnx", "device": "cuda"}, "device is 'cuda' but backend onnxruntime"),
    ({"backend": "onnxruntime", "onnx": "model.onnx", "config_file": "c.yaml", "weights": "w.pth"},
     "parameter config_file does not apply to backend onnxruntime"),
])
def test_bad_backend_parameters_are_refused(params, match):
    with pytest.raises(UserInputError, match=match), RosGraph(None, namespace="/t_backend", **params):
        pass


def test_msm_ros2_refuses_a_missing_onnx_file_in_one_line(tmp_path, monkeypatch, capsys):
    from msm_plugin.ros.node import main

    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    monkeypatch.setenv("ROS_DOMAIN_ID", str(DOMAIN_ID))
    missing = tmp_path / "missing.onnx"
    with pytest.raises(SystemExit) as e:
        main(["--ros-args", "-p", "backend:=onnxruntime", "-p", f"onnx:={missing}"])
    assert e.value.code == 2
    assert capsys.readouterr().err.strip().splitlines()[-1] == f"msm-ros2: error: ONNX file not found: {str(missing)!r}"
