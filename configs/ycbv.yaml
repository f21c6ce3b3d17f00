# YCB-V on top of the paper's settings (configs/paper.yaml). YCB-V has real training images: the paper froze only
# the early flow; here the stem and the first ResNet stage. Paths are yours to give, e.g.
#   epos fit -c configs/paper.yaml -c configs/ycbv.yaml --data.train_source /data/bop/ycbv \
#            --data.train_split train_pbr --data.val_source /data/bop/ycbv --data.val_split test
trainer:
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args:
      save_dir: outputs/ycbv
model:
  frozen_stages: 2
data:
  distance_mm: [400.0, 1400.0]
