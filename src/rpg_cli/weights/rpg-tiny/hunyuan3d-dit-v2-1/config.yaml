model:
  target: hy3dshape.models.denoisers.hunyuandit.HunYuanDiTPlain
  params:
    input_size: 128
    in_channels: 16
    hidden_size: 128
    context_dim: 64
    depth: 5
    num_heads: 4
    mlp_ratio: 4.0
    norm_type: layer
    qk_norm_type: rms
    qk_norm: true
    text_len: 260
    qkv_bias: false
    with_decoupled_ca: false
    use_pos_emb: false
    use_attention_pooling: false
    guidance_cond_proj_dim: null
    num_moe_layers: 0
    num_experts: 2
    moe_top_k: 1
vae:
  target: hy3dshape.models.autoencoders.ShapeVAE
  params:
    num_latents: 128
    embed_dim: 16
    width: 64
    heads: 4
    num_decoder_layers: 2
    num_encoder_layers: 1
    pc_size: 1024
    pc_sharpedge_size: 0
    point_feats: 4
    downsample_ratio: 8
    geo_decoder_downsample_ratio: 1
    geo_decoder_mlp_expand_ratio: 4
    geo_decoder_ln_post: true
    num_freqs: 8
    include_pi: false
    qkv_bias: false
    qk_norm: true
    label_type: binary
    drop_path_rate: 0.0
    scale_factor: 0.6468588595813458
    use_ln_post: true
conditioner:
  target: hy3dshape.models.conditioner.SingleImageEncoder
  params:
    main_image_encoder:
      type: DinoImageEncoder
      kwargs:
        config:
          hidden_size: 64
          num_hidden_layers: 3
          num_attention_heads: 4
          mlp_ratio: 4
          patch_size: 14
          image_size: 112
          num_channels: 3
          hidden_act: gelu
          layer_norm_eps: 1.0e-06
          layerscale_value: 1.0
          use_swiglu_ffn: false
          qkv_bias: true
          hidden_dropout_prob: 0.0
          attention_probs_dropout_prob: 0.0
          drop_path_rate: 0.0
          initializer_range: 0.02
          model_type: dinov2
        image_size: 112
        use_cls_token: true
scheduler:
  target: hy3dshape.schedulers.FlowMatchEulerDiscreteScheduler
  params:
    num_train_timesteps: 1000
image_processor:
  target: hy3dshape.preprocessors.ImageProcessorV2
  params:
    size: 112
    border_ratio: 0.15
rpg:
  cpu_dtype: bf16  # --dtype auto on a native-bf16 CPU (tools/bench_dtype.py: same CD/F as fp32, decoding 1.35x faster)
  guidance: 1.0  # recommended CFG scale for rpg-tiny (the world fine-tune, rpg bench examples: w = 1 interp 0.045 / 0.91 and random 0.050 / 0.87 against w = 2 0.049 / 0.89 and 0.058 / 0.82; v1, tools/bench_guidance.py: w = 1 beats 2 and 5)
  candidates: 3  # samples chosen among by their silhouettes (the world fine-tune, rpg bench examples --candidates 3 against 1: interp CD 0.048 -> 0.045, random 0.052 -> 0.050; v1: examples interp 0.051 -> 0.049, real 0.156 -> 0.139, 25 test renders 0.084 -> 0.082)
  decode_band: null  # hierarchical decoding refines where the sign changes (tools/bench_vae.py --band none: half the queries of band 0.5, |dCD| < 1e-3)
  multiview: true
  max_views: 4
  image_size: 112
  sdf_target: clamp(10 * sdf, -1, 1), positive inside
  dit_trained: true
  training:
    corpus: rpg_cli.corpus
    train_split: train
    val_split: val
    test_split_never_trained: test
    category_rule: LEGACY_CATEGORIES[seed % len(LEGACY_CATEGORIES)]
    categories:
    - chair
    - stool
    - table
    - bench
    - shelf
    - mug
    - bowl
    - vase
    - bottle
    - lamp
    - rocket
    - car
    - airplane
    - sofa
    vae:
      steps: 9007
      decoder_only_finetune_steps: 5289
      wall_s: 3360.5
      final_l1_ema: 0.16003
      shapes: 320
      latent_std: 1.54593
      loss: L1 to clamp(10 sdf, -1, 1) + 1e-5 KL; half full clouds, half 1-4-view
        partial clouds
    dit:
      steps: 6691
      wall_s: 8701.0
      final_mse_ema: 0.56031
      shapes: 240
      views_per_sample: 1-4
      cond_dropout: 0.1
      finetune:
        trainer: tools/train_dit_v2.py --init-from
        init_from: src/rpg_cli/weights/rpg-tiny
        data: tools/make_world_data.py (shape world) train split, --views --appearance
          renders
        families:
        - chair
        - stool
        - table
        - bench
        - shelf
        - mug
        - bowl
        - vase
        - bottle
        - lamp
        - rocket
        - car
        - airplane
        - sofa
        - box
        - ellipsoid
        - cylinder
        - cone
        - capsule
        - torus
        - prism
        - wedge
        - plate
        - folded_plate
        - curved_plate
        - dome
        - framed_panel
        - perforated_sheet
        - pole
        - wireframe
        - tripod
        - lattice
        - revolved
        - spring
        - knot
        - pipe
        - letters
        - gear
        - logo
        - outline
        - fish
        - whale
        - quadruped
        - bird
        - insect
        - snake
        - figure
        - plush
        - plant
        - tree
        - fruit
        - mushroom
        - assembly_union
        - assembly_mixed
        - glass_shell
        rows_per_epoch: 1892
        steps: 10000
        wall_s: 5060.5
        weights: ema
        val_mse: 0.54253
        views_per_sample: 1-4
        cond_dropout: 0.1
        latents_from: best.pt (1af33fbb5620; encoder equal to the shipped VAE's)
        recipe:
          batch: 16
          t_sampling: uniform
          t_logit_mean: 0.0
          t_logit_std: 1.0
          pair_tokens: false
          half_tokens: 0.0
          family_repeat:
            legacy: 2
    renders: 'tools/make_tiny_data.py views: 6 per shape, directions uniform on the
      sphere, look-at the origin, focal chosen so the object spans 85 % of the 112
      px image about the centre (principal point centred), z-buffer splatting of 80k
      surface samples, Lambert shading of the corpus part colours on white'
