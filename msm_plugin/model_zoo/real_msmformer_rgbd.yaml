model:
  _target_: msm_plugin.modeling.test_time.wrapper.TestTimeWrapper
  model:
    _target_: msm_plugin.modeling.zoom_in.refiner.ZoomInRefiner
    first_stage:
      _target_: msm_plugin.checkpoint.pretrained.with_weights
      model:
        _target_: msm_plugin.modeling.meta_arch.msmformer.MSMFormer
        backbone: {_target_: msm_plugin.registry.build_backbone, name: UCNRGBDBackbone, fusion: early,
          embedding_dim: 32, width: 16, out_feature: res_embed, output_stride: 4}
        pixel_decoder: {_target_: msm_plugin.registry.build_pixel_decoder, name: SimplePixelDecoder, in_feature: '${..backbone.out_feature}',
          in_channels: '${..backbone.embedding_dim}', mask_dim: 64, memory_stride: 2}
        transformer_decoder: {_target_: msm_plugin.registry.build_transformer_decoder, name: MSDecoder,
          in_channels: '${..pixel_decoder.in_channels}', num_classes: 2, hidden_dim: 64, num_queries: 20,
          nheads: 4, dim_feedforward: 128, num_layers: 3, mask_dim: '${..pixel_decoder.mask_dim}', num_feature_levels: 1,
          attention_impl: sparse}
        criterion:
          _target_: msm_plugin.modeling.criterion.SetCriterion
          num_classes: ${..transformer_decoder.num_classes}
          matcher: {_target_: msm_plugin.modeling.matcher.HungarianMatcher, cost_class: '${..class_weight}',
            cost_mask: '${..mask_weight}', cost_dice: '${..dice_weight}', num_points: '${..num_points}',
            many_to_one: false}
          class_weight: 2.0
          mask_weight: 5.0
          dice_weight: 5.0
          eos_coef: 0.1
          num_points: 1024
          oversample_ratio: 3.0
          importance_sample_ratio: 0.75
        input_format: rgbd
        pixel_mean: [102.9801, 115.9465, 122.7717]
        pixel_std: [255.0, 255.0, 255.0]
        size_divisibility: 32
        score_threshold: 0.5
        topk: 20
        overlap_threshold: 0.5
      weights: model_zoo://real_msmformer_rgbd.pth
    second_stage:
      _target_: msm_plugin.checkpoint.pretrained.with_weights
      model:
        _target_: msm_plugin.modeling.meta_arch.msmformer.MSMFormer
        backbone: {_target_: msm_plugin.registry.build_backbone, name: UCNRGBDBackbone, fusion: early,
          embedding_dim: 32, width: 16, out_feature: res_embed, output_stride: 4}
        pixel_decoder: {_target_: msm_plugin.registry.build_pixel_decoder, name: SimplePixelDecoder, in_feature: '${..backbone.out_feature}',
          in_channels: '${..backbone.embedding_dim}', mask_dim: 64, memory_stride: 2}
        transformer_decoder: {_target_: msm_plugin.registry.build_transformer_decoder, name: MSDecoder,
          in_channels: '${..pixel_decoder.in_channels}', num_classes: 2, hidden_dim: 64, num_queries: 20,
          nheads: 4, dim_feedforward: 128, num_layers: 3, mask_dim: '${..pixel_decoder.mask_dim}', num_feature_levels: 1,
          attention_impl: sparse}
        criterion:
          _target_: msm_plugin.modeling.criterion.SetCriterion
          num_classes: ${..transformer_decoder.num_classes}
          matcher: {_target_: msm_plugin.modeling.matcher.HungarianMatcher, cost_class: '${..class_weight}',
            cost_mask: '${..mask_weight}', cost_dice: '${..dice_weight}', num_points: '${..num_points}',
            many_to_one: false}
          class_weight: 2.0
          mask_weight: 5.0
          dice_weight: 5.0
          eos_coef: 0.1
          num_points: 1024
          oversample_ratio: 3.0
          importance_sample_ratio: 0.75
        input_format: rgbd
        pixel_mean: [102.9801, 115.9465, 122.7717]
        pixel_std: [255.0, 255.0, 255.0]
        size_divisibility: 32
        score_threshold: 0.5
        topk: 20
        overlap_threshold: 0.5
      weights: model_zoo://real_msmformer_rgbd_zoomin.pth
    crop_size: 96
    keep_unrefined: true
    min_inside: 0.3
    keep_without_depth: true
  input_size: [240, 320]
  table_refiner: {_target_: msm_plugin.modeling.test_time.table_refine.TableRefiner, min_support: 0.3,
    min_share: 0.2, keep_beyond_hull: true, depthless_fraction: 0.5, facing_angle: 60.0, max_added_height: 0.3,
    depthless_support: 0.5, partial_takes: true, min_enclosure: 0.4}
  edge_refiner: {_target_: msm_plugin.modeling.test_time.edge_refine.EdgeRefiner}
  final_edge_refiner: {_target_: msm_plugin.modeling.test_time.edge_refine.EdgeRefiner, band: 2, radius: 9,
    step: 3}
