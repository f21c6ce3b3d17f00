# LM-O on top of the paper's settings (configs/paper.yaml). LM-O has no real training images: the paper froze the
# early and middle flows; here the stem and the first three ResNet stages. Paths are yours to give. From the meshes
# alone (synthetic scenes rendered on the fly):
#   epos fit -c configs/paper.yaml -c configs/lmo.yaml --data.objects /data/bop/lmo/models \
#            --data.val_source /data/bop/lmo --data.val_split test
# or on the BOP training images (e.g. the PBR renders):
#   epos fit -c configs/paper.yaml -c configs/lmo.yaml --data.train_source /data/bop/lmo \
#            --data.train_split train_pbr --data.val_source /data/bop/lmo --data.val_split test
trainer:
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args:
      save_dir: outputs/lmo
model:
  frozen_stages: 4
data:
  object_ids: [1, 5, 6, 8, 9, 10, 11, 12]
  objects_per_image: [3, 8]
  distance_mm: [346.0, 1500.0]
