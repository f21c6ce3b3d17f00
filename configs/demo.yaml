# The embedded default: the seven procedural objects, synthetic scenes rendered on the fly, MobileNetV3-Large
# DeepLabv3+, CPU. Finishes in minutes on 2 cores.
seed_everything: 0
trainer:
  accelerator: cpu
  devices: 1
  max_steps: 300
  val_check_interval: 100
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
  backbone: mobilenet_v3_large
  freeze_bn: false
  optimizer: adam
  lr: 0.001
  log_images_every_n_steps: 50
data:
  objects: procedural
  num_fragments: 16
  image_width: 320
  image_height: 240
  train_source: synthetic
  val_source: synthetic
  train_samples: 100000
  val_samples: 16
  objects_per_image: [2, 5]
  distance_mm: [300.0, 700.0]
  batch_size: 4
  num_workers: 2
