"""The networks in Flax NNX (NHWC), one module per network, each with a frozen config
dataclass, the module, and ``load(dir) -> (model, meta)``: ``ecdpt`` (ECDPT ViT-S/16 + GeM,
global descriptors), ``superevent`` (keypoints), ``dinov2`` + ``depthanyevent`` (depth),
``lens`` (the LENS spiking network), ``eventvlad_denoiser`` + ``eventvlad`` (EventVLAD's
denoiser, VGG16 + NetVLAD), ``e2vid`` (E2VID reconstruction), ``resnet`` + ``apgem``
(ResNet101-AP-GeM); ``gem`` is GeM pooling (with a learnable p), ``layers`` the layers they
share (attention, GELU)."""
