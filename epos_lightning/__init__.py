"""epos-lightning: EPOS 6D object pose estimation (Hodan, Barath, Matas, CVPR 2020) in PyTorch Lightning.

The pipeline is visible in the sub-packages: ``objects`` (meshes, symmetries, fragments) -> ``render`` (pyrender,
ground-truth maps) -> ``data`` (datasets, DataModule) -> ``model`` (DeepLabv3+, loss) -> ``inference``
(correspondences) -> ``fitting`` (batched PnP-RANSAC) -> ``eval`` (BOP19 errors and recall). ``geometry`` holds the
camera conventions every stage shares, ``bop`` the BOP file formats, ``lit`` the Lightning wrappers.
"""

__version__ = "0.1.0"
