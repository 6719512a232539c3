"""The stages around the networks: frames in, per-window features out.

``retrieval``: ECDPT + GeM global descriptors, blockwise cosine top-k, device meshes;
``keypoints``: SuperEvent keypoints and descriptors (NMS, top-k, bilinear sampling);
``depth``: Depth AnyEvent depth maps (pre- and post-processing, recurrent scans);
``eventvlad``: EventVLAD's denoiser inputs and descriptors; ``e2vid``: E2VID reconstructions
(the recurrent state, the frames, Event-LAB's colour passes); ``lens``: LENS's sequence
matching, its dilated ground truth and recall tie bands.
"""
