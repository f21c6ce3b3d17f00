# The embedded default: the seven procedural objects, synthetic scenes rendered on the fly, DeepLabv3+ (separable
# ASPP and decoder) on an ImageNet-pretrained EfficientNet-Lite0 (output stride 16; the weights come with the
# `pretrained` extra), CPU. `make demo` trains it for 20 minutes on 2 cores: max_time ends the run, and the learning
# rate decays to 0 at that time (decay_by_time), whatever the machine's speed; max_steps is only an upper bound.
# The recipe of scripts/efficiency_study.py (README, "Learning efficiency"): each scene is rendered whole at
# 320x240 and cut into 4 training windows of 160x128 around its objects (about the size of the largest object at
# the nearest distance, 131 px; the network sees whole frames at test time), batch norm statistics frozen (the
# paper's setting), the coordinate loss weighted 30 instead of the paper's 100, and 1600 fitting iterations.
seed_everything: 0
trainer:
  accelerator: cpu
  devices: 1
  max_steps: 2400
  max_time: "00:00:20:00"
  val_check_interval: 1000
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
        save_last: true
        save_top_k: 1
        filename: best-{step}
model:
  backbone: efficientnet_lite0
  backbone_weights: imagenet
  freeze_bn: true
  optimizer: adam
  lr: 0.001
  decay_by_time: true
  lambda2: 30.0
  fit_max_iterations: 1600
  log_images_every_n_steps: 100
  pose_validation: true
  pose_val_images: 8
data:
  objects: procedural
  num_fragments: 16
  image_width: 320
  image_height: 240
  train_source: synthetic
  val_source: synthetic
  train_crop: [160, 128]
  crops_per_image: 4
  train_samples: 19200
  val_samples: 16
  objects_per_image: [3, 6]
  distance_mm: [250.0, 600.0]
  batch_size: 8
  num_workers: 2
