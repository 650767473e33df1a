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
    embed_dim: 16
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
    scale_factor: 0.8032653799137309
    use_ln_post: true
    num_encoder_layers: 1
    num_latents: 128
    width: 64
    heads: 4
    num_decoder_layers: 2
    pc_size: 1024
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
  guidance: 2  # recommended CFG scale (the 16,000-step EMA in vae_xs-world's space, tools/bench_e2e.py --seeds 0,3,6, mean F / min F / CD: w = 2 0.908 / 0.832 / 0.0459 against w = 1 0.882 / 0.786 / 0.0521; rpg bench examples interp w = 2 0.039 / 0.928 against 0.050 / 0.894)
  candidates: 6  # samples chosen among by silhouette IoU; against 3 (seeds S..S+2, a subset): 50 test renders random --gt-cameras (runs/recon_test --shard 0/2) CD-L1 / F 0.0624 / 0.805 against 0.0702 / 0.777; rpg bench examples random / interp 0.0374 / 0.929, 0.0370 / 0.946 against 0.0407 / 0.904, 0.0371 / 0.944; tools/bench_e2e.py --seeds 0,6,12 0.931 / 0.865 / 0.0399 against 0.909 / 0.836 / 0.0438; real interp 0.065 against 0.078; README command cold 13.4 s against 11.8 s
  silhouette_fit_steps: 30  # steps fitting the chosen sample to the silhouettes (extract, geometry.silhouette_fit; --fit-steps 0 turns it off); against none: 100 test renders random --gt-cameras (rpg bench runs/recon_test) CD-L1 / F 0.0645 / 0.805 -> 0.0478 / 0.887 (paired dF +0.082, 62 better, 5 worse; 46 -> 70 of 100 at F >= 0.85); rpg bench examples random / interp 0.0374 / 0.929, 0.0370 / 0.946 -> 0.0362 / 0.947, 0.0357 / 0.959; real random / inv / pad / interp 0.116 / 0.072 / 0.063 / 0.065 -> 0.108 / 0.074 / 0.065 / 0.066; photos IoU plush / seahorse / truck 0.849 / 0.750 / 0.893 -> 0.925 / 0.848 / 0.945
  decode_band: null
  cpu_dtype: bf16  # where the CPU has native bf16 (else fp32); 2-core EPYC with avx512_bf16, 2 threads, against fp32: rpg bench examples random / interp 0.0407 / 0.904, 0.0371 / 0.944 against 0.0408 / 0.909, 0.0374 / 0.944 in 57 s against 63 s; tools/bench_e2e.py --seeds 0,3,6 0.908 / 0.835 / 0.0445 against 0.907 / 0.836 / 0.0447
  multiview: true
  max_views: 4
  image_size: 112
  sdf_target: clamp(10 * sdf, -1, 1), positive inside
  dit_trained: true
  training:
    generation: v2
    corpus: rpg_cli.corpus (shape world)
    data: tools/make_world_data.py plan.json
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
    train_split: train
    val_split: val
    test_split_never_trained: test
    vae:
      trainer: tools/train_vae_v2.py
      size: rpg-tiny (width 64, 128 x 16 tokens)
      init_from: src/rpg_cli/weights/rpg-tiny
      steps: 6000
      wall_s: 2119.9
      shapes: 5000
      val_l1:
        full: 0.08612
        full_sign: 0.86322
        partial_half: 0.16841
        partial_half_sign: 0.80805
      latent_std: 1.24492
      bf16_autocast: false
      loss: L1 to clamp(10 sdf, -1, 1) + 1e-5 KL; full and 1-4-view partial clouds;
        half near-surface, half uniform volume supervision
    dit:
      trainer: tools/train_dit_v2.py
      size: rpg-tiny (hidden 128, depth 5)
      steps: 16000
      wall_s: 7781.9
      rows_per_epoch: 6274
      val_mse: 0.81765
      views_per_sample: 1-4
      cond_dropout: 0.1
      bf16_autocast: false
      vae_tag: 722c1ccc8a2e
      val_step: 16000
      init_from: src/rpg_cli/weights/rpg-tiny
      new_latent_space: true
      recipe:
        batch: 16
        t_sampling: uniform
        t_logit_mean: 0.0
        t_logit_std: 1.0
        pair_tokens: false
        half_tokens: 0.0
        family_repeat:
          legacy: 2
    renders: 'tools/make_world_data.py --views --appearance: bench camera protocol,
      seeded appearance, 112 px object crops; DINO inputs by the pipeline''s preprocess_image
      (mask = depth > 0)'
