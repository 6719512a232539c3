"""Re-ranking a shortlist: one query's k candidates in, a re-ordered shortlist out.

``matching``: L2 ratio-test (and mutual) nearest-neighbour matching of keypoint descriptors;
``homography``: the fixed-budget homography RANSAC; ``pairs``: one (query, reference) pair's
match set and homography inlier count (matching, then RANSAC); ``fusion``: the keypoint-inlier
and depth-SSIM re-ranks that fuse those scores into the global distance, ``vmap``-ped over a
batch of queries.
"""
