# The embedded default: the seven procedural objects, synthetic scenes rendered on the fly, DeepLabv3+ (separable ASPP
# and decoder) on an ImageNet-pretrained EfficientNet-Lite0 (the weights come with the `pretrained` extra), CPU. Output
# stride 32: the encoder's last stages undilated, as ImageNet trained them (the decoder still brings in the stride-4
# features, so the maps stay at stride 4); a step costs 0.74x the one at 16, and at 20 minutes three pairs of trainings
# gave AR 28.8 against 26.1, 18.4 against 14.7 and 21.5 against 14.1 over four fitter seeds each (README, 2026-12-24).
# Per image it learns less (the learning curves: 36.9 against 43.4 at 8,000 images), so it suits this 20-minute budget,
# not longer training (--model.output_stride 16). `make demo` trains it for 20 minutes on 2 cores: max_time is the
# budget, and the learning rate decays to 0 at it (model.decay_by_time), so a slow machine trains fewer steps of the
# same schedule and a fast one uses all its time; max_steps (4000) is only a cap, well above the fastest 20 minutes
# measured (2105 steps, 7.07 images/s, 2026-12-24), so that a faster machine trains all 20 minutes too. One epoch is the
# whole run (train_samples = max_steps * batch_size). The fitter draws the paper's 400 hypotheses per instance and,
# where the best pose so far explains few correspondences, up to 3600 more (fit_poses' adaptive extra_iterations): at
# this stage of training few correspondences are correct, and scripts/fitter_study.py measured AR 11.8 -> 14.2 on the
# 20-minute checkpoint of 2026-12-20 from up to 1200 to up to 3600 more (README, "The fitter's side"). The scenes follow
# from the objects and the camera: each object is placed where its diameter spans 20-50 % of the image height
# (data.object_size; the test set: 20-40 %), not at fixed distances. Each training scene holds 6-10 objects (repeated
# where the set has fewer): a quarter of its pixels are foreground instead of 15 % with 3-6, and only those pixels teach
# fragments and coordinates (scripts/efficiency_study.py at 20 minutes, 2026-12-21: AR 13.8 against 9.4, object IoU 73
# against 43 %). n = 64 fragments, the paper's: in the fragment ablation of b529e16 (20 minutes each, decayed by time) n
# = 64 gave AR 30.2 against 18.6 for n = 16 (both over four fitter seeds), 13.3 against 10.0 % correct correspondences;
# the fresh-clone demo with n = 64 (2ec11ca) AR 25.1 against 17.9 with n = 16 (b529e16); the ablation at output stride
# 32 (afff0cd) 36.2 against 24.6. The layers outside the backbone (ASPP, decoder, heads), which start from random
# weights, learn at 3x the ImageNet backbone's rate (model.head_lr_scale): at 20 minutes three pairs of trainings
# (training seeds 0, 1, 2) gave AR 30.7 against 24.6, 31.0 against 31.0 and 32.5 against 25.7 over four fitter seeds
# each (README, 2026-12-25); its learning curve falls behind one rate from 16,000 images on, so for longer training
# --model.head_lr_scale 1 as well.
seed_everything: 0
trainer:
  accelerator: cpu
  devices: 1
  max_steps: 4000
  max_time: "00:00:20:00"
  val_check_interval: 500
  check_val_every_n_epoch: null
  log_every_n_steps: 10
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args:
      save_dir: outputs/demo
      name: lightning
      default_hp_metric: false
  callbacks:
    - class_path: lightning.pytorch.callbacks.RichProgressBar
    - class_path: epos_lightning.lit.callbacks.TrainingSpeed
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor
      init_args:
        logging_interval: step
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        monitor: val/loss
        mode: min
        save_top_k: 1
        filename: best-{step}
    - class_path: epos_lightning.lit.callbacks.LastCheckpoint  # final-step last.ckpt; after ModelCheckpoint (best)
model:
  backbone: efficientnet_lite0
  backbone_weights: imagenet
  output_stride: 32
  freeze_bn: false
  decay_by_time: true
  head_lr_scale: 3
  optimizer:
    class_path: torch.optim.Adam
    init_args: {lr: 0.001}
  fit:
    max_iterations: 400
  log_images_every_n_steps: 100
  pose_validation: true
  pose_val_images: 8
data:
  objects: procedural
  num_fragments: 64
  image_width: 320
  image_height: 240
  train_source: synthetic
  val_source: synthetic
  train_samples: 16000
  val_samples: 16
  objects_per_image: [6, 10]
  object_size: [0.2, 0.5]
  batch_size: 4
  num_workers: 2
