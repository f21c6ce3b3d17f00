# The paper's settings (Sec. 4.1), shared by the BOP datasets: n = 64 fragments, 640x480, DeepLabv3+ at output
# stride 8 with ASPP rates 12/24/36 (ResNet-101 in place of Xception-65), frozen batch-norm statistics, lr 1e-4 with
# SGD momentum 0.9, poly decay and weight decay 4e-5 (the authors' code). Not used alone: a dataset overlay after
# it names the objects, their distances and how much of the backbone stays frozen, e.g.
#   epos fit -c configs/paper.yaml -c configs/lmo.yaml --data.objects /data/bop/lmo/models \
#            --data.val_source /data/bop/lmo --data.val_split test
# A local backbone checkpoint (e.g. torchvision's ResNet-101): --model.backbone_weights resnet101.pth
seed_everything: 0
trainer:
  accelerator: auto
  devices: auto
  max_steps: 200000
  val_check_interval: 5000
  check_val_every_n_epoch: null
  log_every_n_steps: 50
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args:
      save_dir: outputs/bop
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
        save_top_k: 3
        filename: best-{step}
    - class_path: epos_lightning.lit.callbacks.LastCheckpoint  # final-step last.ckpt; after ModelCheckpoint (best)
model:
  backbone: resnet101
  freeze_bn: true
  frozen_stages: 4
  optimizer:
    class_path: torch.optim.SGD
    init_args: {lr: 0.0001, momentum: 0.9}
  weight_decay: 0.00004
  poly_power: 0.9
  log_images_every_n_steps: 1000
data:
  objects: null
  object_ids: null
  num_fragments: 64
  image_width: 640
  image_height: 480
  train_source: synthetic
  val_source: null
  train_samples: 100000
  val_samples: 200
  objects_per_image: [3, 8]
  distance_mm: [346.0, 1500.0]
  batch_size: 4
  num_workers: 4
  use_masks_visib: true
