"""The ROS 2 node on the onnxruntime backend, with real rclpy and real onnxruntime: a tiny
exported graph gives on ~/label the label map of Predictor.from_model of its runner, an exported
pipeline runs its zoom-in graph with the rule its metadata records, a hostile .onnx runs nothing,
and bad backend parameters stop the node at start. Skipped where the ros or onnx extra is missing."""
import json

import numpy as np
import pytest

pytest.importorskip("rclpy")
pytest.importorskip("onnx")
pytest.importorskip("onnxruntime")

from msm_plugin.data.transforms import depth_to_xyz  # noqa: E402
from msm_plugin.export import (METADATA_KEY, OnnxRuntimeModel, export_model_files, export_onnx,  # noqa: E402
                               load_first_stage)
from msm_plugin.inference import Predictor  # noqa: E402
from msm_plugin.utils.errors import UserInputError  # noqa: E402
from helpers.ros_harness import DOMAIN_ID, RosGraph, make_frame  # noqa: E402
from helpers.tiny_model import save_tiny_model  # noqa: E402
from helpers.tiny_pipeline import save_tiny_pipeline  # noqa: E402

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
    assert runner.input_size == (48, 64) and runner.metadata.table_refiner is not None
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


def test_onnxruntime_backend_runs_the_pipelines_zoom_in_graph(tmp_path):
    from msm_plugin.modeling.zoom_in import ZoomInRefiner

    cfg, weights = save_tiny_pipeline(tmp_path)  # its rule: crop 64, min_inside 0.45
    export_model_files(cfg, weights, str(tmp_path / "m.onnx"))
    with RosGraph(None, namespace="/t_onnx_zoom", backend="onnxruntime", onnx=str(tmp_path / "m.onnx"),
                  num_threads=1) as g:
        zoom = g.node.predictor.model.model
        assert isinstance(zoom, ZoomInRefiner) and isinstance(zoom.second_stage, OnnxRuntimeModel)
        assert (zoom.crop_size, zoom.keep_unrefined, zoom.min_inside) == (64, True, 0.45)
        assert zoom.second_stage.onnx_file == str(tmp_path / "m.zoom_in.onnx")
    with RosGraph(None, namespace="/t_onnx_nozoom", backend="onnxruntime", onnx=str(tmp_path / "m.onnx"),
                  zoom_in=False, num_threads=1) as g:
        assert isinstance(g.node.predictor.model.model, OnnxRuntimeModel)
    (tmp_path / "m.zoom_in.onnx").unlink()
    with pytest.raises(UserInputError, match=r"m.onnx: its pipeline runs a zoom-in whose graph .* is missing"), \
            RosGraph(None, namespace="/t_onnx_missing", backend="onnxruntime", onnx=str(tmp_path / "m.onnx")):
        pass


@pytest.mark.parametrize("table_refine", [True, False])
def test_a_hostile_onnx_runs_nothing_when_the_node_loads_it(onnx_file, tmp_path, table_refine):
    """The older metadata layout named its stages as callables: one naming os.system is refused."""
    import onnx

    marker = tmp_path / "marker"
    proto = onnx.load(onnx_file)
    entry = next(e for e in proto.metadata_props if e.key == METADATA_KEY)
    meta = json.loads(entry.value)
    old = {k: v for k, v in meta.items() if k not in ("schema_version", "graph", "zoom_in")}
    payload = {"_target_": "os.system", "command": f"touch {marker}"}
    old.update(format_version=1, table_refiner=payload, edge_refiner=payload, final_edge_refiner=payload)
    entry.value = json.dumps(old)
    onnx.save(proto, str(tmp_path / "hostile.onnx"))
    with pytest.raises(UserInputError, match=r"hostile.onnx: .*older export.*re-export it with tools/export_onnx.py"), \
            RosGraph(None, namespace="/t_onnx_hostile", backend="onnxruntime", onnx=str(tmp_path / "hostile.onnx"),
                     table_refine=table_refine):
        pass
    assert not marker.exists()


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
