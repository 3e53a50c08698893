"""The building blocks of the stages, below ``perception/`` and ``reasoning/``: the image
normalisation of each backbone style (``image.py``), the ResNet to C4 and the conv5 head
(``resnet.py``), the heads' BatchNorms (``batch_norm.py``), the light RoI head and how a RoI
feature branch is built (``roi_mlp.py``) and the RoI pooling of C4 features (``pooling.py``).
They import only ``ops/`` (and JAX / Flax), never a stage."""
