# T-LESS on top of the paper's settings (configs/paper.yaml). T-LESS has real training images: the paper froze only
# the early flow; here the stem and the first ResNet stage. Paths are yours to give, e.g.
#   epos fit -c configs/paper.yaml -c configs/tless.yaml --data.train_source /data/bop/tless \
#            --data.train_split train_pbr --data.val_source /data/bop/tless --data.val_split test_primesense
trainer:
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args:
      save_dir: outputs/tless
model:
  frozen_stages: 2
data:
  objects_per_image: [4, 12]
  distance_mm: [600.0, 1000.0]
  max_instances: 32
