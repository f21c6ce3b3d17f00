# Your own objects from their meshes alone: synthetic scenes of them rendered on the fly (random poses, lighting,
# your background photos or procedural ones), validated on synthetic scenes too. First prepare the meshes:
#   epos objects prepare my_meshes --out my_objects --units mm
#   epos fit -c configs/own_objects.yaml --data.objects my_objects --data.backgrounds_dir my_photos
# data.objects is yours to give (a folder written by `epos objects prepare`); data.backgrounds_dir is optional.
# Each object is placed where its diameter spans 20-50 % of the shorter image side (data.object_size); set
# data.distance_mm to the camera distances your images will show the objects at, if you know them, and
# data.image_width/height to the aspect ratio of your camera (images are resized to this size, never cropped).
# Each scene holds 6-10 objects (repeated where you have fewer), as in configs/demo.yaml: the fragment and
# coordinate losses learn only from object pixels, and fuller scenes gave the demo AR 13.8 against 9.4 at 20 minutes.
# MobileNetV3-Large DeepLabv3+ with Adam, n = 64 fragments (the paper's; also the demo's, ahead of n = 16 in its
# fragment ablation), 640x480: meant for one GPU; on a CPU use smaller images (e.g. --data.image_width 320
# --data.image_height 240).
seed_everything: 0
trainer:
  accelerator: auto
  devices: 1
  max_steps: 50000
  val_check_interval: 1000
  check_val_every_n_epoch: null
  log_every_n_steps: 20
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args:
      save_dir: outputs/own_objects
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
        save_top_k: 1
        filename: best-{step}
    - class_path: epos_lightning.lit.callbacks.LastCheckpoint  # final-step last.ckpt; after ModelCheckpoint (best)
model:
  backbone: mobilenet_v3_large
  freeze_bn: false
  optimizer:
    class_path: torch.optim.Adam
    init_args: {lr: 0.001}
  log_images_every_n_steps: 500
data:
  objects: null
  backgrounds_dir: null
  num_fragments: 64
  image_width: 640
  image_height: 480
  train_source: synthetic
  val_source: synthetic
  train_samples: 100000
  val_samples: 32
  objects_per_image: [6, 10]
  distance_mm: null
  object_size: [0.2, 0.5]
  batch_size: 8
  num_workers: 4
