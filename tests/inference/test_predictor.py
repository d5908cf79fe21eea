"""msm_plugin.inference.Predictor on a tiny seeded model and a box scene: one result type, the
config's test-time stages (input size, table refiner) in both config layouts, from_model, and
TestTimeWrapper's transparent state dict."""
import numpy as np
import pytest
import torch

from helpers.tiny_model import box_frame, save_tiny_model, tiny_config

from msm_plugin.inference import Prediction, Predictor, zoom_in_rule
from msm_plugin.utils.errors import UserInputError


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    d = tmp_path_factory.mktemp("tiny")
    cfg, w = save_tiny_model(d)
    legacy, _ = save_tiny_model(d, legacy=True)
    return cfg, legacy, w


@pytest.fixture(scope="module")
def frame():
    return box_frame()[0]


def _same(a: Prediction, b: Prediction):
    np.testing.assert_array_equal(a.label_map, b.label_map)
    np.testing.assert_array_equal(a.model_label_map, b.model_label_map)
    np.testing.assert_array_equal(a.confidence, b.confidence)
    assert a.scores == b.scores


def test_prediction_is_numpy_at_the_frame_size_with_masks_per_id(tiny, frame):
    p = Predictor(tiny[0], tiny[2])
    assert p.input_size == (48, 64)
    pred = p(frame)
    h, w = frame.bgr.shape[:2]
    assert pred.label_map.shape == (h, w) and pred.label_map.dtype == np.int64
    assert pred.model_label_map.shape == (h, w) and pred.model_label_map.dtype == np.int64
    assert pred.confidence.shape == (h, w) and pred.confidence.dtype == np.float32
    assert 0.0 <= pred.confidence.min() and pred.confidence.max() <= 1.0
    n = int(pred.label_map.max())
    assert n >= 1 and pred.masks.shape == (n, h, w) and pred.masks.dtype == bool
    for k in range(n):
        np.testing.assert_array_equal(pred.masks[k], pred.label_map == k + 1)
    assert set(pred.scores) == {int(i) for i in np.unique(pred.label_map) if i > 0}
    assert pred.table_plane is not None and pred.table_plane.normal.shape == (3,)
    _same(pred, p.predict(frame.bgr, frame.xyz))


def test_the_real_config_chains_edge_table_and_edge_refiners(frame):
    from msm_plugin.config import instantiate
    from msm_plugin.modeling.test_time import EdgeRefiner

    cfg = tiny_config(edges=True)
    torch.manual_seed(0)
    p = Predictor.from_model(instantiate(cfg.model))
    w = p.model
    assert isinstance(w.edge_refiner, EdgeRefiner) and isinstance(w.final_edge_refiner, EdgeRefiner)
    assert w.final_edge_refiner.band < w.edge_refiner.band  # the second pass only trims the depth outlines
    pred = p(frame)
    scores = Predictor.from_model(w.model, input_size=w.input_size)(frame).scores  # the model's own
    snapped = w.edge_refiner(pred.model_label_map, frame.bgr, frame.xyz)
    assert not np.array_equal(snapped, pred.model_label_map)  # the box scene's outlines move
    refined, _ = w.table_refiner(snapped, frame.xyz, scores, plane=pred.table_plane)
    np.testing.assert_array_equal(pred.label_map, w.final_edge_refiner(refined, frame.bgr, frame.xyz))
    # every stage's map comes with the prediction, in the order the stages ran
    stages = pred.stage_label_maps
    assert list(stages) == ["model", "edges", "table", "final_edges"]
    for name, expected in (("model", pred.model_label_map), ("edges", snapped), ("table", refined),
                           ("final_edges", pred.label_map)):
        np.testing.assert_array_equal(stages[name], expected, err_msg=name)
    assert Predictor.from_model(w.model, input_size=w.input_size)(frame).stage_label_maps == {}  # no stage ran


def test_zoom_in_crops_come_at_the_zoom_in_configs_input_size(tiny, frame, tmp_path):
    from msm_plugin.config import LazyConfig
    from msm_plugin.modeling.zoom_in import ZoomInRefiner

    cfg = LazyConfig.load(tiny[0])
    cfg.model.input_size = [32, 32]
    cfg.model.table_refiner = None
    LazyConfig.save(cfg, str(tmp_path / "zoom.yaml"))
    p = Predictor(tiny[0], tiny[2], zoom_in_config_file=str(tmp_path / "zoom.yaml"), zoom_in_weights=tiny[2])
    zoom = p.model.model
    assert isinstance(zoom, ZoomInRefiner) and zoom.crop_size == 32 and zoom.keep_unrefined
    pred = p(frame)
    np.testing.assert_array_equal(pred.model_label_map, Predictor(tiny[0], tiny[2])(frame).model_label_map)
    # the table refiner starts from the zoom-in's map (the two stages alone), not the first stage's
    alone = Predictor.from_model(zoom, input_size=p.input_size)(frame)
    np.testing.assert_array_equal(pred.stage_label_maps["model"], alone.label_map)
    # a zoom-in config without a square input size: the crop size of the shipped pipeline's
    # zoom-in settings (its config's ZoomInRefiner), the settings that config gives the crops
    q = Predictor(tiny[0], tiny[2], zoom_in_config_file=tiny[0], zoom_in_weights=tiny[2])
    rule = zoom_in_rule()
    if rule is not None:
        assert q.model.model.crop_size == rule["crop_size"] and q.model.model.min_inside == rule["min_inside"]


def test_the_table_refiner_refines_the_model_map_with_the_one_plane(tiny, frame):
    p = Predictor(tiny[0], tiny[2])
    pred = p(frame)
    model_scores = Predictor(tiny[0], tiny[2], table_refine=False)(frame).scores
    expected, scores = p.table_refiner(pred.model_label_map, frame.xyz, model_scores, plane=pred.table_plane)
    np.testing.assert_array_equal(pred.label_map, expected)
    assert pred.scores == {i: s for i, s in scores.items() if (expected == i).any()}
    # seeded: the same plane as the one shared, chosen with the map it refines
    plane = p.table_refiner.fit_plane(frame.xyz, objects=pred.model_label_map)
    np.testing.assert_array_equal(plane.normal, pred.table_plane.normal)


def test_table_refine_off_keeps_the_model_map_and_fits_no_plane(tiny, frame):
    on = Predictor(tiny[0], tiny[2])(frame)
    off = Predictor(tiny[0], tiny[2], table_refine=False)(frame)
    np.testing.assert_array_equal(off.label_map, off.model_label_map)
    np.testing.assert_array_equal(off.model_label_map, on.model_label_map)
    assert off.table_plane is None


def test_a_legacy_yaml_with_a_demo_entry_gives_the_same_prediction(tiny, frame):
    _same(Predictor(tiny[0], tiny[2])(frame), Predictor(tiny[1], tiny[2])(frame))
    _same(Predictor(tiny[0], tiny[2], table_refine=False)(frame),
          Predictor(tiny[1], tiny[2], table_refine=False)(frame))


def test_input_size_argument_replaces_the_configs(tiny, frame):
    p = Predictor(tiny[0], tiny[2], input_size=(32, 48), table_refine=False)
    assert p.input_size == (32, 48)
    assert p(frame).label_map.shape == frame.bgr.shape[:2]


def test_from_model_wraps_a_built_model(tiny, frame):
    from msm_plugin.modeling.test_time import trained_model

    p = Predictor(tiny[0], tiny[2])
    q = Predictor.from_model(trained_model(p.model), input_size=(48, 64), table_refine=p.table_refiner)
    _same(p(frame), q(frame))
    r = Predictor.from_model(trained_model(p.model), input_size=(48, 64))
    assert r.table_refiner is None and r(frame).table_plane is None
    s = Predictor.from_model(trained_model(p.model), input_size=(48, 64), table_refine=True)
    assert vars(s.table_refiner) == vars(p.table_refiner)  # the defaults are the config's settings
    _same(p(frame), s(frame))


def test_bad_arguments_are_user_errors(tiny, tmp_path, frame):
    with pytest.raises(UserInputError, match="weights"):
        Predictor(tiny[0])
    with pytest.raises(UserInputError, match="zoom-in"):
        Predictor(tiny[0], tiny[2], zoom_in_config_file=tiny[0])
    with pytest.raises(FileNotFoundError, match="nope.pth"):
        Predictor(tiny[0], str(tmp_path / "nope.pth"))
    from msm_plugin.config import LazyConfig

    cfg = LazyConfig.load(tiny[0])
    cfg.model.table_refiner = None
    LazyConfig.save(cfg, str(tmp_path / "no_refiner.yaml"))
    with pytest.raises(UserInputError, match="no table refiner"):
        Predictor(str(tmp_path / "no_refiner.yaml"), tiny[2], table_refine=True)
    with pytest.raises(UserInputError, match="uint8"):
        Predictor(tiny[0], tiny[2]).predict(frame.bgr.astype(np.float32), frame.xyz)


def test_wrapper_state_dict_and_parameters_are_the_models():
    from msm_plugin.config import instantiate

    cfg = tiny_config()
    torch.manual_seed(0)
    wrapper = instantiate(cfg.model)
    inner = wrapper.model
    assert list(wrapper.state_dict()) == list(inner.state_dict())
    assert sum(p.numel() for p in wrapper.parameters()) == sum(p.numel() for p in inner.parameters())
    torch.manual_seed(1)
    other = instantiate(cfg.model)
    other.load_state_dict(wrapper.state_dict())
    for (k, a), (_, b) in zip(wrapper.state_dict().items(), other.state_dict().items()):
        assert torch.equal(a, b), k


def test_the_shipped_model_runs_its_shipped_zoom_in_network_unless_told_not_to(tiny):
    import os

    from msm_plugin.model_zoo import DEFAULT_CONFIG, FIRST_STAGE_WEIGHTS, ZOOM_IN_WEIGHTS
    from msm_plugin.modeling.zoom_in import ZoomInRefiner

    if not all(os.path.isfile(f) for f in (DEFAULT_CONFIG, FIRST_STAGE_WEIGHTS, ZOOM_IN_WEIGHTS)):
        pytest.skip("no shipped model and zoom-in network in msm_plugin/model_zoo")
    shipped = Predictor().model.model  # the config's pipeline, its zoom-in settings from the config
    assert isinstance(shipped, ZoomInRefiner) and shipped.crop_size == 96
    assert shipped.keep_unrefined and shipped.min_inside == 0.3
    assert zoom_in_rule(DEFAULT_CONFIG) == zoom_in_rule() and zoom_in_rule()["crop_size"] == 96
    first = Predictor(zoom_in=False).model.model
    assert not isinstance(first, ZoomInRefiner)
    torch.testing.assert_close(first.state_dict(), shipped.first_stage.state_dict())
    # a config of your own runs no zoom-in unless asked: then the shipped one, with its settings
    assert not isinstance(Predictor(tiny[0], tiny[2]).model.model, ZoomInRefiner)
    asked = Predictor(tiny[0], tiny[2], zoom_in=True).model.model
    assert isinstance(asked, ZoomInRefiner) and asked.crop_size == 96 and asked.min_inside == 0.3
    torch.testing.assert_close(asked.second_stage.state_dict(), shipped.second_stage.state_dict())
    with pytest.raises(UserInputError, match="zoom-in turned off"):
        Predictor(tiny[0], tiny[2], zoom_in=False, zoom_in_config_file=tiny[0], zoom_in_weights=tiny[2])


def test_a_pipeline_config_names_its_networks_weights(tiny, frame, tmp_path):
    """A config whose networks load their own weights (``with_weights``) needs no weights file;
    one whose network names none is refused, naming the empty key."""
    from omegaconf import OmegaConf

    from msm_plugin.config import LazyConfig
    from msm_plugin.modeling.zoom_in import ZoomInRefiner

    cfg = LazyConfig.load(tiny[0])
    net = cfg.model.model
    cfg.model.model = OmegaConf.create({
        "_target_": "msm_plugin.modeling.zoom_in.ZoomInRefiner",
        "first_stage": {"_target_": "msm_plugin.checkpoint.pretrained.with_weights", "model": net, "weights": tiny[2]},
        "second_stage": {"_target_": "msm_plugin.checkpoint.pretrained.with_weights", "model": net, "weights": ""},
        "crop_size": 32, "keep_unrefined": True, "min_inside": 0.25})
    LazyConfig.save(cfg, str(tmp_path / "unset.yaml"))
    with pytest.raises(UserInputError, match="model.model.second_stage.weights is empty"):
        Predictor(str(tmp_path / "unset.yaml"))
    cfg.model.model.second_stage.weights = tiny[2]
    LazyConfig.save(cfg, str(tmp_path / "pipeline.yaml"))
    p = Predictor(str(tmp_path / "pipeline.yaml"))
    zoom = p.model.model
    assert isinstance(zoom, ZoomInRefiner) and (zoom.crop_size, zoom.min_inside) == (32, 0.25)
    assert zoom_in_rule(str(tmp_path / "pipeline.yaml")) == {"crop_size": 32, "keep_unrefined": True,
                                                             "min_inside": 0.25}
    # the same pipeline as the first stage's config with that network as its zoom-in
    composed = Predictor(tiny[0], tiny[2], zoom_in_config_file=tiny[0], zoom_in_weights=tiny[2])
    composed.model.model.crop_size, composed.model.model.min_inside = 32, 0.25
    np.testing.assert_array_equal(p(frame).label_map, composed(frame).label_map)
    # --no-zoom-in: the pipeline's first stage alone, as its own config runs it
    np.testing.assert_array_equal(Predictor(str(tmp_path / "pipeline.yaml"), zoom_in=False)(frame).label_map,
                                  Predictor(tiny[0], tiny[2])(frame).label_map)
    with pytest.raises(UserInputError, match="needs its weights"):
        Predictor(tiny[0])  # a config of one network, no weights


def test_precision_bf16_runs_the_whole_pipeline_and_agrees_with_fp32(tiny, frame, monkeypatch):
    from msm_plugin.modeling import MSMFormer
    from msm_plugin.utils import precision

    monkeypatch.setattr(precision, "_warned", set())
    fp32 = Predictor(tiny[0], tiny[2])(frame)
    p = Predictor(tiny[0], tiny[2], precision="bf16")
    assert [m.precision for m in p.model.modules() if isinstance(m, MSMFormer)] == ["bf16"]
    bf16 = p(frame)
    assert bf16.label_map.shape == fp32.label_map.shape and bf16.confidence.dtype == np.float32
    # bf16 moves a few boundary pixels at most on this frame
    assert (bf16.model_label_map == fp32.model_label_map).mean() >= 0.95
    monkeypatch.setenv("MSM_BF16_NATIVE", "0")
    _same(Predictor(tiny[0], tiny[2], precision="auto")(frame), fp32)  # auto is fp32 there: bit for bit
    with pytest.raises(UserInputError, match="precision='half'"):
        Predictor(tiny[0], tiny[2], precision="half")
