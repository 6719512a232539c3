"""The networks in Flax NNX (NHWC), one module per network, each with a frozen config
dataclass, the module, and ``load(dir) -> (model, meta)``: ``ecdpt`` (global descriptors),
``superevent`` (keypoints), ``dinov2`` + ``depthanyevent`` (depth); ``layers`` holds the
layers they share (attention, GELU)."""
